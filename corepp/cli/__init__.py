"""The ``corepp`` command line: one subcommand per job, one module per command family under ``corepp/cli/``.

:data:`COMMANDS` is the usage text (name -> one line); :mod:`corepp.cli.commands` maps each name to its
function, importing every command module directly (a reader follows the import to the code). Printing the
usage needs no command module: they pull in torch and the whole library (≈6.5 s on a 2-core machine against
≈0.15 s for the usage alone, README "Command line"), so :func:`main` imports :mod:`corepp.cli.commands` only
once it has a command to run — the one import of the package that waits (``tests/test_imports.py`` pins it).
A new command is one line here and one in :mod:`corepp.cli.commands` (a test checks they name the same
commands).
"""

from __future__ import annotations

import sys

from corepp.errors import CoreppError

COMMANDS: dict[str, str] = {
    "synth": "write synthetic harvester recordings in the public layout (or --report)",
    "train-decoder": "stage 1: train the DeepSDF decoder + latents",
    "reconstruct": "latent optimisation with the decoder frozen",
    "complete-cloud": "complete a partial cloud PLY (or a frame) by fitting the decoder's latent and pose",
    "train-encoder": "stage 2: train the CoRe++ or CoRe encoder",
    "fit-baseline": "fit the oriented-box linear regression on train + val",
    "complete": "complete one frame (or a tuber of a dataset) and print its volume",
    "evaluate": "evaluate methods on a dataset split and write the paper's tables",
    "compare": "published per-frame results beside an evaluation, on the frames both have",
    "predict": "per-frame and per-tuber volumes of recordings without ground truth",
    "bench": "per-stage timings of the paper-faithful and the fastest path",
    "fit-volume-head": "fit the latent -> volume head to a decoder's exact mesher",
}


# Commands whose rerun picks up where an interrupted run stopped.
RESUMABLE = frozenset({"evaluate", "predict", "train-decoder", "train-encoder"})


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: corepp COMMAND [options]   (corepp COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name.ljust(width)}  {help_}" for name, help_ in COMMANDS.items()]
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
    # Here, not at the top: the usage above must not wait for torch (see the module docstring).
    from corepp.cli.commands import HANDLERS

    try:
        return int(HANDLERS[name](rest) or 0)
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
