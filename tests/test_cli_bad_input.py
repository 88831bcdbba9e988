"""Bad options of `demo` and `bench loop` are one error line and exit 2, refused before anything starts; the
shared dispatcher of the console scripts maps errors, Ctrl-C and a closed pipe to exit codes."""

from __future__ import annotations

import subprocess
import sys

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


def test_dispatch_maps_errors_to_exit_codes(capsys):
    from vtol_companion.cli import dispatch
    from vtol_companion.errors import ConfigError

    def fails():
        raise ConfigError("x.y: must be positive, got -1")

    def interrupted():
        raise KeyboardInterrupt

    assert dispatch("prog", "cmd", lambda: None) == 0
    assert dispatch("prog", "cmd", lambda: 3) == 3
    assert dispatch("prog", "cmd", fails) == 2
    assert capsys.readouterr().err == "prog cmd: error: x.y: must be positive, got -1\n"
    assert dispatch("prog", "cmd", interrupted) == 130
    assert capsys.readouterr().err == "prog cmd: interrupted\n"


def test_a_reader_leaving_the_pipe_ends_quietly():
    # In a subprocess: the broken-pipe branch points the process's stdout at /dev/null.
    code = (
        "import sys\n"
        "from vtol_companion.cli import dispatch\n"
        "def write():\n"
        "    raise BrokenPipeError\n"
        "sys.exit(dispatch('prog', 'cmd', write))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stderr) == (0, "")


def test_a_command_builds_only_its_own_options():
    """`run` must not pay for `bench`'s options (they import every benchmark module); `bench --help` still lists
    them, and the top-level help lists every command. A fresh interpreter, so that nothing is imported yet."""
    probe = (
        "import sys\n"
        "from vtol_companion.cli import build_parser\n"
        "parser, table = build_parser(sys.argv[1])\n"
        "print(any(m.startswith('vtol_companion.bench.') for m in sys.modules), sorted(table))\n"
    )
    for command, bench_imported in (("run", False), ("", False), ("bench", True)):
        out = subprocess.run([sys.executable, "-c", probe, command], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        imported, names = out.stdout.split(" ", 1)
        assert imported == str(bench_imported), (command, out.stdout)
        assert "'bench'" in names and "'run'" in names
    help_out = subprocess.run([sys.executable, "-c", "from vtol_companion.cli import main; main(['bench', '--help'])"],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
    assert "--only" in help_out.stdout and "--loop-duration" in help_out.stdout
