"""Each ``corepp`` subcommand's function, imported directly from its module (the usage lines are in
:data:`corepp.cli.COMMANDS`). Every function takes the arguments after the command name and returns an exit
code; :func:`corepp.cli.main` turns a :class:`~corepp.errors.CoreppError` into one line.
"""

from __future__ import annotations

from collections.abc import Callable

from corepp.cli import bench, compare, complete, complete_cloud, evaluate, predict, synth, train, volume_head

__all__ = ["HANDLERS"]

HANDLERS: dict[str, Callable[[list[str]], int]] = {
    "synth": synth.main,
    "train-decoder": train.train_decoder_main,
    "reconstruct": train.reconstruct_main,
    "complete-cloud": complete_cloud.cli_main,
    "train-encoder": train.train_encoder_main,
    "fit-baseline": train.fit_baseline_main,
    "complete": complete.cli_main,
    "evaluate": evaluate.cli_main,
    "compare": compare.cli_main,
    "predict": predict.cli_main,
    "bench": bench.cli_main,
    "fit-volume-head": volume_head.cli_main,
}
