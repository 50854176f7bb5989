"""``rmp-bench``: the benchmark's command line.

Subcommands (each a typed dataclass turned into argparse options):

- ``rmp-bench run``: data -> train -> evaluate -> leaderboard -> plots (default: the paper suite,
  three envs, methods expert/rmpfusion/mlp/mlp-large, seeds 0 1 2); ``--suite quick`` for a smoke
  run; ``--env``, ``--method``, ``--seeds``, ``--out``, ``--workers`` select.
- ``rmp-bench data generate|verify [--env ...] [--data-dir data] [--size paper|quick]``.
- ``rmp-bench train`` / ``rmp-bench evaluate``: the two halves of ``run`` for the selected cells.
- ``rmp-bench leaderboard [--out results]``: prints the aggregated table (mean ± 95 % CI over seeds).
- ``rmp-bench plot [--out results]``: redraws the plots from the cells' saved rollouts.
- ``rmp-bench generalize``: the trained Franka cells with 2 and 3 cylinders (no retraining).
- ``rmp-bench finetune``: PPO from the BC checkpoints (``rmpfusion+ppo``, ``mlp+ppo``) and from
  scratch (``ppo``) on the env reward; rows land in the same leaderboard.
- ``rmp-bench data export-minari``: the datasets as Minari datasets.

Expected failures (bad arguments, a dataset that fails its checksum, a missing file or checkpoint, an
invalid cell file, an output directory another run holds) end the command with ONE line on stderr,
``rmp-bench <command>: error: <what was wrong and how to fix it>``, and exit code 2 (arguments) or 1
(everything else); set ``RMP_BENCH_TRACEBACK=1`` to get the traceback instead. Anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
from pathlib import Path

from benchmarks.backends import BACKENDS
from benchmarks.runner import ENVS, METHODS, SuiteConfig

__all__ = ["main"]


def _add_dataclass(parser: argparse.ArgumentParser, cls) -> None:
    help_lines = {}
    doc = cls.__doc__ or ""
    for line in doc.splitlines():
        line = line.strip()
        if ":" in line and line.split(":")[0].isidentifier():
            help_lines[line.split(":")[0]] = line.split(":", 1)[1].strip()
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else None
        kw = {"help": help_lines.get(f.name, "").replace("``", ""), "default": default}
        if f.name == "envs":
            parser.add_argument("--env", dest="envs", nargs="+", **kw)
        elif f.name == "methods":
            parser.add_argument("--method", dest="methods", nargs="+", choices=METHODS, **kw)
        elif f.name == "seeds":
            parser.add_argument("--seeds", nargs="+", type=int, **kw)
        elif isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        elif f.name == "backend":
            parser.add_argument(flag, choices=BACKENDS, **kw)
        elif f.name == "suite":
            parser.add_argument(flag, choices=("paper", "quick"), **kw)
        elif isinstance(default, int):
            parser.add_argument(flag, type=int, **kw)
        else:
            parser.add_argument(flag, **kw)


def _suite(args) -> SuiteConfig:
    names = {f.name for f in dataclasses.fields(SuiteConfig)}
    kw = {k: v for k, v in vars(args).items() if k in names}
    for k in ("envs", "methods", "seeds"):
        kw[k] = None if kw[k] is None else tuple(kw[k])
    return SuiteConfig(**kw)


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (``prog: error: ... (see prog --help)``), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Exceptions the package raises with a message meant for the user (no traceback needed)."""
    from benchmarks.datasets import DatasetChecksumError
    from benchmarks.runner import RunLockedError

    return (
        DatasetChecksumError,
        RunLockedError,
        FileNotFoundError,
        NotADirectoryError,
        ValueError,
        ImportError,
    )


def _one_line(err: BaseException) -> str:
    """The message on one line; an OS error the system raised gets its file name spelled out."""
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        return f"{err.strerror}: {os.fspath(err.filename)}"
    return " ".join(str(err).split()) or type(err).__name__


def _require_cells(out: Path) -> None:
    if not (out / "cells").is_dir():
        raise FileNotFoundError(
            f"no benchmark cells in {out}/cells; run `rmp-bench run --out {out}` first "
            "(or pass the --out of an earlier run)"
        )


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="rmp-bench", description="RMPfusion imitation benchmark")
    sub = p.add_subparsers(dest="command", required=True)
    for name, text in (
        ("run", "data -> train -> evaluate -> leaderboard -> plots"),
        ("train", "train the selected cells (checkpoints, learning curves)"),
        ("evaluate", "evaluate the trained cells (leaderboard rows)"),
    ):
        _add_dataclass(sub.add_parser(name, help=text), SuiteConfig)
    d = sub.add_parser("data", help="generate or verify datasets")
    d.add_argument("action", choices=("generate", "verify", "export-minari"))
    d.add_argument("--env", dest="envs", nargs="+", default=list(ENVS))
    d.add_argument("--data-dir", default="data")
    d.add_argument("--size", choices=("paper", "quick"), default="paper")
    d.add_argument("--split", nargs="+", choices=("train", "test"), default=["train", "test"])
    d.add_argument("--minari-root", default=None, help="export-minari: Minari datasets root")
    from benchmarks.finetune import add_finetune_arguments

    add_finetune_arguments(
        sub.add_parser("finetune", help="PPO (SB3) from the BC checkpoints, and from scratch")
    )
    g = sub.add_parser("generalize", help="evaluate trained Franka cells with 2 and 3 cylinders")
    g.add_argument("--out", default="results")
    g.add_argument("--n-obstacles", nargs="+", type=int, default=[2, 3])
    for name in ("leaderboard", "plot"):
        q = sub.add_parser(
            name,
            help="print the aggregated leaderboard" if name == "leaderboard" else "redraw plots",
        )
        q.add_argument("--out", default="results")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``rmp-bench`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code.

    Raises:
        SystemExit: For ``--help`` and bad arguments (code 2, one line on stderr).
    """
    args = build_parser().parse_args(argv)
    from benchmarks.runner import output_lock

    out = getattr(args, "out", None) if args.command in _WRITING_COMMANDS else None
    try:
        with output_lock(out) if out is not None else contextlib.nullcontext():
            return _main(args)
    except KeyboardInterrupt as err:
        if os.environ.get("RMP_BENCH_TRACEBACK"):
            raise
        print(
            f"rmp-bench {args.command}: interrupted: {_interrupt_summary(err, out)}",
            file=sys.stderr,
        )
        return 130
    except _expected_errors() as err:
        if os.environ.get("RMP_BENCH_TRACEBACK"):
            raise
        print(f"rmp-bench {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 1


_WRITING_COMMANDS = ("run", "train", "evaluate", "generalize", "finetune")
"""Commands that write into ``--out``: they hold its lock (one run per output directory)."""


def _interrupt_summary(err: KeyboardInterrupt, out: str | None) -> str:
    from benchmarks.runner import RunInterrupted

    if isinstance(err, RunInterrupted):
        return str(err)
    if out is None:
        return "stopped by Ctrl-C; rerun the same command"
    done = len(list(Path(out).glob("cells/*/row.json")))
    return (
        f"stopped by Ctrl-C; {done} finished cells are kept in {out}/cells. Rerun the same command "
        "to resume: finished cells are skipped"
    )


def _main(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(1)
    if args.command == "run":
        from benchmarks.runner import run_suite

        return 1 if run_suite(_suite(args)) else 0
    if args.command in ("train", "evaluate"):
        from benchmarks.runner import cell_configs, ensure_data, run_cells, write_results

        cfg = _suite(args)
        data_dir = cfg.resolved_data_dir()
        shas = ensure_data(cfg.envs, data_dir, "paper" if cfg.suite == "paper" else "quick")
        cells = cell_configs(cfg, shas)
        fails = run_cells(
            cells,
            Path(cfg.out),
            data_dir,
            workers=cfg.resolved_workers(len(cells)),
            stage="train" if args.command == "train" else "all",
            backend=cfg.backend,
            address=cfg.address,
        )
        if args.command == "evaluate":
            write_results(Path(cfg.out), plots=False)
        return 1 if fails else 0
    if args.command == "data" and args.action == "export-minari":
        from benchmarks.minari_export import main_export

        root = ["--minari-root", args.minari_root] if args.minari_root else []
        return main_export(
            ["--env", *args.envs, "--data-dir", args.data_dir, "--split", *args.split, *root]
        )
    if args.command == "data":
        import time

        from benchmarks.datasets import generate_dataset, verify_dataset

        code = 0
        for e in args.envs:
            for split in ("train", "test"):
                if args.action == "generate":
                    t0 = time.perf_counter()
                    ds = generate_dataset(e, split, args.data_dir, args.size)
                    print(
                        f"{e} {split}: {len(ds)} samples, sha256 {ds.sha256} ({time.perf_counter() - t0:.1f} s)"
                    )
                else:
                    try:
                        print(f"{e} {split}: OK sha256 {verify_dataset(e, split, args.data_dir)}")
                    except Exception as err:  # report every dataset, then fail
                        print(f"{e} {split}: FAILED {err}")
                        code = 1
        return code
    if args.command == "finetune":
        from benchmarks.finetune import main_finetune
        from benchmarks.runner import write_results

        code = main_finetune(args)
        write_results(Path(args.out), plots=False)
        return code
    if args.command == "generalize":
        from benchmarks.generalize import run_generalization
        from benchmarks.runner import write_results

        _require_cells(Path(args.out))
        run_generalization(Path(args.out), tuple(args.n_obstacles))
        write_results(Path(args.out), plots=False)
        return 0
    if args.command == "leaderboard":
        from benchmarks.leaderboard import aggregate, read_leaderboard, to_markdown

        path = Path(args.out) / "leaderboard.csv"
        if not path.exists():
            print(
                f"no leaderboard at {path}; run `rmp-bench run --out {args.out}` first",
                file=sys.stderr,
            )
            return 1
        print(to_markdown(aggregate(read_leaderboard(path))))
        return 0
    if args.command == "plot":
        from benchmarks.plots import plot_all

        _require_cells(Path(args.out))
        for p in plot_all(Path(args.out)):
            print(p)
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
