"""Benchmarks for `vtol-companion bench`.

Each ``bench_<name>.py`` module here exposes ``NAME``, ``DESCRIPTION``, ``add_arguments(parser)`` (options
prefixed with its name to stay unique), ``run(args) -> dict`` (JSON-serialisable, every figure with its
baseline measured in the same run) and ``format_text(result) -> str``.
"""
