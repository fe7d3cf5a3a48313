"""The ``corepp`` command line: one subcommand per job, each implemented next to the code it drives.

Each entry maps a subcommand to ``module:function``; the function takes the remaining arguments
(``list[str]``) and returns an exit code. Modules are imported only when their command runs, so
``corepp --help`` is instant and one broken optional piece cannot take the whole CLI down.
"""

from __future__ import annotations

import importlib
import sys

from corepp.errors import CoreppError

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("corepp.synth.cli:main", "write synthetic harvester recordings in the public layout (or --report)"),
    "train-decoder": ("corepp.train.cli:train_decoder_main", "stage 1: train the DeepSDF decoder + latents"),
    "reconstruct": ("corepp.train.cli:reconstruct_main", "latent optimisation with the decoder frozen"),
    "complete-cloud": ("corepp.complete_cloud:cli_main",
                       "complete a partial cloud PLY (or a frame) by fitting the decoder's latent and pose"),
    "train-encoder": ("corepp.train.cli:train_encoder_main", "stage 2: train the CoRe++ or CoRe encoder"),
    "fit-baseline": ("corepp.train.cli:fit_baseline_main", "fit the oriented-box linear regression on train + val"),
    "complete": ("corepp.cli.complete:cli_main", "complete one frame (or a tuber of a dataset) and print its volume"),
    "evaluate": ("corepp.cli.evaluate:cli_main", "evaluate methods on a dataset split and write the paper's tables"),
    "compare": ("corepp.compare:cli_main", "published per-frame results beside an evaluation, on the frames both have"),
    "predict": ("corepp.cli.predict:cli_main", "per-frame and per-tuber volumes of recordings without ground truth"),
    "bench": ("corepp.bench:cli_main", "per-stage timings of the paper-faithful and the fastest path"),
    "fit-volume-head": ("corepp.volume_head:cli_main", "fit the latent -> volume head to a decoder's exact mesher"),
}


# Commands whose rerun picks up where an interrupted run stopped.
RESUMABLE = frozenset({"evaluate", "predict", "train-decoder", "train-encoder"})


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: corepp COMMAND [options]   (corepp COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name.ljust(width)}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``corepp`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"corepp: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name = COMMANDS[name][0].split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(func(rest) or 0)
    except CoreppError as err:
        print(f"corepp {name}: error: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        # The file system said no (read-only, full, a link loop in a dataset): one line naming the file.
        print(f"corepp {name}: error: {_os_error(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        # Results are written row by row (evaluate) or checkpointed (training): what finished is kept.
        hint = "; rerun to resume" if name in RESUMABLE else ""
        print(f"corepp {name}: interrupted{hint}", file=sys.stderr)
        return 130


def _os_error(err: OSError) -> str:
    """``<file>: <reason>`` of an OSError (both files for a rename), without Python's ``[Errno N]``."""
    reason = err.strerror or str(err)
    files = [f for f in (err.filename, err.filename2) if f is not None]
    return f"{' -> '.join(str(f) for f in files)}: {reason}" if files else reason

