"""Argument handling shared by the train.* entry points.

Standard library only: every entry point builds its parser from here and answers
--help before it imports JAX, MuJoCo or drsmc_jax (which take seconds to load).
"""
from __future__ import annotations

import argparse
import sys

# the built-in controllers in registry order (drsmc_jax.controllers.names(); tests check
# the two agree), for --controller choices without importing drsmc_jax
CONTROLLERS = ("pid", "ladrc", "smc", "drsmc")
# the twin's excitation for the actuation network's logs (collect_actuator_data, reproduce)
EXCITE_RUNS = 64  # runs, one random reference each
EXCITE_RUN_S = 8.0  # length of each run [s]
EXCITE_SEED = 0  # seed of the references and of the twin's noise


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The description (a module docstring) keeps its line breaks, and every option shows
    its default, unless its help already says it in words ("(default: ...)")."""

    def _get_help_string(self, action):
        if "(default:" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def help_requested(argv=None) -> bool:
    """-h, --help or an abbreviation of it (--h, --he, ...) among the arguments, before any
    '--'. A false alarm (say --h where it is ambiguous) costs only parsing the arguments
    once more: the same parser then reports the same error main() would."""
    for a in sys.argv[1:] if argv is None else argv:
        if a == "--":
            return False
        if a == "-h" or (len(a) > 2 and "--help".startswith(a)):
            return True
    return False


def base_parser(description: str, prog: str | None = None) -> argparse.ArgumentParser:
    """--config and --set; `prog` is the usage line's command, e.g. "python -m train.simulate"."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    p.add_argument("--config", default=None, help="TOML config file, or a shipped one by name: default, paper "
                   "(default: configs/default.toml)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config field (repeatable), e.g. --set arm.n_substeps=2")
    return p


def tuning_parser(description: str, controllers_allowed, prog: str | None = None) -> argparse.ArgumentParser:
    """base_parser plus the options of the tuning commands (train.tuning_cli runs them)."""
    p = base_parser(description, prog)
    p.add_argument("--controller", default="drsmc", choices=controllers_allowed, help="controller to tune")
    p.add_argument("--out", default="runs/tune", help="folder for gains JSON, checkpoints and summaries")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (multi-host; coordinator from the environment)")
    return p


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def entry(main) -> None:
    """Run a command's main() with JAX's persistent compilation cache on (drsmc_jax.compile_cache),
    every program kept: every `python -m train.X` but the benchmarks, which time compiles, starts here."""
    from drsmc_jax import compile_cache
    compile_cache.enable(min_compile_secs=0.0)
    main()
