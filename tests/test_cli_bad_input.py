"""Bad options of `demo` and `bench loop` are one error line and exit 2, refused before anything starts."""

from __future__ import annotations

import pytest

from vtol_companion.cli import main


def _one_error_line(capsys, command: str) -> str:
    """The one error line on stderr (bench prints its "== NAME: ..." header line before running a benchmark)."""
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("== ")]
    assert len(err) == 1 and err[0].startswith(f"vtol-companion {command}: error:"), err
    return err[0]


def test_demo_unwritable_out_directory(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    assert main(["demo", "--quiet", "--out", str(blocker / "out")]) == 2
    assert f"--out {str(blocker / 'out')!r}: cannot create directory" in _one_error_line(capsys, "demo")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--loop-rate", "0"], "--loop-rate: must be in [10, 2000] Hz"),
        (["--loop-rate", "nan"], "--loop-rate"),
        (["--loop-duration", "0"], "--loop-duration: must be in (0, 3600] s"),
        (["--loop-duration", "-1"], "--loop-duration"),
    ],
)
def test_bench_loop_bad_options(capsys, argv, needle):
    assert main(["bench", "--only", "loop", *argv]) == 2
    assert needle in _one_error_line(capsys, "bench")
