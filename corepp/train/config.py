"""Training configs and named schedules.

The defaults are the paper's schedule (paper, "Training procedure" and "Data input, preprocessing,
augmentation, and postprocessing" in section 2.2). The paper's 1001-epoch decoder run on 2,607 shapes
takes weeks on a 2-core CPU, so scaled schedules are offered as named presets. They are scaled by *samples
seen*, not by shrinking the networks: the architectures stay exactly the paper's, only the number of shapes,
augmented copies, samples per step and epochs change, and learning-rate milestones sit at the same fractions
of training as in the paper (halving at 30 %, 60 %, 90 %; the encoder's exponential decay reaches the same
final factor 0.97**100).

``bf16`` in every config means "bf16 autocast where the hardware computes it natively" (AMX/AVX512-BF16 CPUs,
bf16 GPUs; :mod:`corepp.accel`); elsewhere float32 runs, because emulated bf16 is slower. The training
manifests record the precision that ran.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Literal

from corepp.cli_config import cli
from corepp.config_io import Added, DictConfig, Migration
from corepp.errors import CoreppError


@dataclass(frozen=True)
class DecoderTrainConfig(DictConfig):
    """Stage 1: the DeepSDF auto-decoder (decoder + one latent per training shape)."""

    latent_size: int = field(default=32, metadata=cli("latent size (the paper's is 32)", min=1))
    epochs: int = field(default=1001, metadata=cli(
        "epochs; alone it keeps the preset's lr milestones at the same fractions of training", min=1))
    shapes_per_batch: int = 16
    samples_per_shape: int = 16384  # per shape per step, half positive, half negative
    samples_kept_per_shape: int = 200_000  # SDF samples cached per shape (the paper keeps 100k pos + 100k neg)
    augment_copies: int = field(default=10, metadata=cli(  # augmented copies per training tuber (paper: 10)
        "augmented copies of each training shape", min=0))
    lr_decoder: float = 5e-4
    lr_latent: float = 1e-3
    latent_init_std: float = 1.0  # latents start as N(0, (latent_init_std / sqrt(L))^2) (DeepSDF's CodeInitStdDev)
    lr_halve_every: int = 300  # epochs
    code_reg_lambda: float = 1e-4
    code_reg_ramp_epochs: int = 100
    clamp_m: float = 0.01  # DeepSDF's clamp of 0.1 on unit-sphere shapes is ~1 cm on a tuber
    dropout: float = 0.2
    snapshot_every: int = 10
    val_every: int = 10  # epochs between validation (Chamfer of reconstructed val shapes)
    val_shapes: int = 0  # 0 = all val shapes
    val_reconstruct_iters: int = 800
    val_samples_per_iter: int = 8192
    val_meshing: Literal["hull", "mcubes", "adaptive", "star"] = "adaptive"
    bf16: bool = True  # where native (module docstring)
    seed: int = field(default=0, metadata=cli("seed"))


@dataclass(frozen=True)
class ReconstructConfig(DictConfig):
    """Latent optimisation with the decoder frozen (DeepSDF's inference; paper: 800 iterations).

    Use :meth:`with_iterations` to change the number of iterations: it keeps the lr decay at the same
    fraction of the run.
    """

    iterations: int = field(default=800, metadata=cli("latent optimisation iterations", min=1))
    lr: float = 0.1
    lr_decay_at: int = 400  # multiply lr by 0.1 here
    samples_per_iter: int = field(default=8192, metadata=cli("SDF samples per shape and iteration", min=1))
    shapes_per_batch: int = field(default=16, metadata=cli(
        "shapes optimised together (memory grows with it times --samples-per-iter; each latent is independent)",
        min=1))
    clamp_m: float = 0.01
    code_reg_lambda: float = 1e-4
    bf16: bool = True  # where native (module docstring)
    seed: int = field(default=0, metadata=cli("seed of the sampled points"))

    def with_iterations(self, iterations: int, **overrides: Any) -> ReconstructConfig:
        """This schedule run for ``iterations``, the lr decay at the same fraction of it (half, by default)."""
        decay_at = self.lr_decay_at * iterations // self.iterations
        return replace(self, iterations=iterations, lr_decay_at=decay_at, **overrides)


Arch = Literal["corepp", "core"]


@dataclass(frozen=True)
class EncoderTrainConfig(DictConfig):
    """Stage 2: an image encoder trained onto the frozen decoder's latents.

    The defaults are CoRe++'s; :data:`ARCH_DEFAULTS` says what CoRe trains differently.
    """

    MIGRATIONS: ClassVar[tuple[Migration, ...]] = (
        Added("perturb_copies", 0, why="encoders trained before nuisance augmentation saw the recorded frames only"),
        Added("ema_decay", 0.0, why="encoders trained before weight averaging validated and saved the last step's "
                                    "weights"),
        Added("w_volume", 0.0, why="encoders trained before the volume term learnt from the latent loss alone"),
        Added("volume_scale_ml", 100.0, why="the volume term's unit, added with it (unused at w_volume 0)"),
    )

    arch: Arch = field(default="corepp", metadata=cli("encoder: CoRe++ or its predecessor CoRe"))
    epochs: int = field(default=100, metadata=cli(
        "epochs; alone it keeps the preset's final learning rate", min=1))
    batch_size: int = 12
    lr: float = field(default=1e-4, metadata=cli(
        "starting learning rate (a fine-tune from --init-from wants less); alone it keeps the preset's final rate",
        min=1e-12))
    weight_decay: float = 1e-6
    lr_gamma: float = 0.97  # exponential decay per epoch
    w_mse: float = 1.0
    w_contrastive: float = field(default=0.05, metadata=cli("ablation: weight of the contrastive term", min=0.0))
    contrastive_margin: float = 0.5
    # "sum" over the batch's pairs is the paper's (and the reference's hinge-embedding loss, 12 x 12 pairs at
    # batch 12); "mean" averages each term over its pairs, about 100x weaker at batch 12 (the cpu presets).
    contrastive_reduction: Literal["sum", "mean"] = field(default="sum", metadata=cli(
        "contrastive term summed over the batch's pairs (the paper) or averaged", flag="--contrastive"))
    loss: Literal["mse", "l1"] = field(default="mse", metadata=cli("ablation: latent loss"))  # CoRe used L1
    rotate_deg: float = 45.0
    flip: bool = True
    brightness: float = 0.5
    saturation: float = 0.5
    hue: float = 0.1
    frames_per_tuber: int = field(default=0, metadata=cli("frames of each training tuber per epoch (0 = all)", min=0))
    # Frame nuisances as augmentation (corepp.train.nuisance; issue #19): K perturbed copies of every training
    # frame, prepared once; each batch takes every frame as recorded or as one of its copies.
    perturb_copies: int = field(default=0, metadata=cli(
        "perturbed copies of each training frame (random skirt, holes, mask, noise, camera height, brightness)",
        min=0))
    val_frames_per_tuber: int = field(default=0, metadata=cli(
        "validation frames per val tuber (0 = all; more frames steady the best-epoch choice)", min=0))
    # Weight averaging (not in the paper): validate and export an exponential moving average of the weights,
    # updated after every optimiser step, against validation RMSEs that swing 3-8 ml between neighbouring
    # epochs. Measured on our CPU fine-tunes it smooths the curve but shrinks volumes toward the mean (README,
    # Training), so the presets leave it off.
    ema_decay: float = field(default=0.0, metadata=cli(
        "weight averaging: validate and export a moving average of the weights with this decay per step (0 = off, "
        "the paper; 0.99 averages about the last 100 steps)", min=0.0))
    # Volume term (not in the paper): the latent loss weighs every dimension alike, so it lets predictions shrink
    # toward the mean shape: the largest tubers come out small and the smallest large (README, Training). The
    # frozen volume head (corepp.volume_head, fitted to this decoder's mesher) turns each predicted latent into a
    # volume, differentiably; the term is its error against the tuber's true mesh volume, in millilitres to
    # first order (corepp.train.encoder.volume_loss) and in units of volume_scale_ml, squared: it weighs absolute
    # millilitres, the unit the RMSE is reported in.
    w_volume: float = field(default=0.0, metadata=cli(
        "weight of a volume term: about ((volume head's volume of the predicted latent - true volume) / 100 ml)^2 "
        "per frame, through the frozen head fitted to --decoder (0 = off, the paper)", min=0.0))
    volume_scale_ml: float = 100.0
    val_meshing: Literal["hull", "mcubes", "adaptive", "star"] = "hull"
    val_metric: Literal["volume_rmse", "chamfer"] = "volume_rmse"  # CoRe validated with marching cubes + Chamfer
    bf16: bool = True  # where native (module docstring)
    seed: int = field(default=0, metadata=cli("seed"))

    def __post_init__(self) -> None:
        if self.volume_scale_ml <= 0:
            raise CoreppError(f"volume_scale_ml must be positive, got {self.volume_scale_ml:g}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise CoreppError(f"--ema-decay must be in [0, 1), got {self.ema_decay:g} (at 1 the average never leaves "
                              "the starting weights)")


#: What CoRe (the predecessor the paper compares with) trains differently from CoRe++: the L1 latent loss, no
#: contrastive term, and validation by marching cubes and Chamfer distance (paper, "Training procedure" in
#: section 2.2). :func:`encoder_preset` applies them under any explicit override.
ARCH_DEFAULTS: dict[Arch, dict[str, Any]] = {
    "corepp": {},
    "core": {"loss": "l1", "w_contrastive": 0.0, "val_meshing": "mcubes", "val_metric": "chamfer"},
}


DECODER_PRESETS: dict[str, DecoderTrainConfig] = {
    "paper": DecoderTrainConfig(),
    # Fits this 2-core CPU in about 20 minutes on ~200 training tubers: 2 augmented copies, 2,048 samples per
    # shape per step, 8 shapes per step, 30 epochs; milestones at the paper's fractions of training.
    # Latents: each latent is updated once per epoch, so 30 epochs give it 30 Adam steps where the paper gives
    # 1,001. With the paper's lr (1e-3) and init (std 1/sqrt(L), norm ~1) the latents stay at their random
    # start (measured: latent PCA flat, the top component explains 6 % of the variance, volume spread over all
    # of them), which no image encoder can learn to predict. So the latent lr is scaled by the same factor
    # (1e-3 x 1001/30 ~ 3e-2, the paper's total latent travel) and the latents start near zero (std 0.1/sqrt(L)),
    # so that the codes are shaped by the shapes rather than by the initialisation. Dropout is
    # off: with so few steps, dropout's train/eval mismatch dominates (measured after 150 steps on 5 shapes:
    # inside/outside agreement of the eval-mode decoder 46 % with dropout 0.2, see README).
    "cpu": DecoderTrainConfig(
        epochs=30,
        shapes_per_batch=8,
        samples_per_shape=2048,
        samples_kept_per_shape=50_000,
        augment_copies=2,
        lr_latent=3e-2,
        latent_init_std=0.1,
        lr_halve_every=9,
        code_reg_ramp_epochs=3,
        dropout=0.0,
        snapshot_every=5,
        val_every=10,
        val_shapes=4,
        val_reconstruct_iters=100,
        val_samples_per_iter=2048,
    ),
    # A few steps on a few shapes: used by the tests.
    "smoke": DecoderTrainConfig(
        epochs=40,
        shapes_per_batch=4,
        samples_per_shape=512,
        samples_kept_per_shape=8_000,
        augment_copies=0,
        lr_halve_every=1000,
        code_reg_ramp_epochs=1,
        snapshot_every=20,
        val_every=20,
        val_shapes=1,
        val_reconstruct_iters=20,
        val_samples_per_iter=1024,
        dropout=0.0,
        val_meshing="mcubes",
    ),
}

_PAPER_ENCODER = EncoderTrainConfig()


def _encoder_schedule(base: EncoderTrainConfig, epochs: int, **changes: Any) -> EncoderTrainConfig:
    """``base`` run for ``epochs`` with the per-epoch decay that ends at the paper's final factor (0.97**100)."""
    gamma = _PAPER_ENCODER.lr_gamma ** (_PAPER_ENCODER.epochs / epochs)
    return replace(base, epochs=epochs, lr_gamma=gamma, **changes)


# 14 epochs (about 40 minutes per encoder on one core for ~1,200 training frames); the decay per epoch is
# chosen so training ends at the paper's 0.97**100.
# Best-epoch selection uses the mesher we ship (star): selecting by the hull's volumes, which run ~30 %
# small, would favour epochs whose latents decode to oversized shapes; star is as exact as the adaptive
# grid at about 1/60 of its decoder queries, which makes validation a small part of an epoch.
# The contrastive term is averaged over pairs here (the weights shipped so far trained with it): summed,
# at w 0.05 it outweighs the MSE on our small-norm latents (latents start at std 0.1/sqrt(L)).
_CPU_ENCODER = _encoder_schedule(_PAPER_ENCODER, 14, lr=3e-4, frames_per_tuber=12, val_frames_per_tuber=2,
                                 val_meshing="star", contrastive_reduction="mean")

ENCODER_PRESETS: dict[str, EncoderTrainConfig] = {
    "paper": _PAPER_ENCODER,
    "cpu": _CPU_ENCODER,
    # The same at 30 epochs (decay 0.97**(100/30) per epoch, again ending at 0.97**100): about 1 h per encoder
    # on one AMX core (120 s/epoch CoRe++, 103 s CoRe, measured), many hours without native bf16. On 14 epochs
    # the MSE-trained CoRe++ encoder was still shrinking its volumes toward the mean (test slope 0.85 against
    # CoRe's 0.96) with the lr already down to 4 %; this gives both losses room. Not yet run to the end.
    "cpu-long": _encoder_schedule(_CPU_ENCODER, 30),
    "smoke": replace(_PAPER_ENCODER, epochs=2, batch_size=4, frames_per_tuber=2, val_frames_per_tuber=1),
}

#: The schedule ``corepp train-decoder`` / ``train-encoder`` run without ``--preset`` (and the Makefile's).
DEFAULT_PRESET = "cpu"


def decoder_preset(name: str, **overrides: Any) -> DecoderTrainConfig:
    """A named decoder schedule with optional field overrides (None = the preset's value).

    Overriding ``epochs`` alone keeps the preset's milestones at the same fractions of training: the lr
    halving period and the code regulariser's ramp are scaled with it (unless overridden too).
    """
    if name not in DECODER_PRESETS:
        raise CoreppError(f"unknown decoder preset {name!r}; choose one of {sorted(DECODER_PRESETS)}")
    base = DECODER_PRESETS[name]
    given = {k: v for k, v in overrides.items() if v is not None}
    if "epochs" in given and given["epochs"] != base.epochs:
        ratio = given["epochs"] / base.epochs
        given.setdefault("lr_halve_every", max(1, round(base.lr_halve_every * ratio)))
        given.setdefault("code_reg_ramp_epochs", max(1, round(base.code_reg_ramp_epochs * ratio)))
    return replace(base, **given)


def encoder_preset(name: str, **overrides: Any) -> EncoderTrainConfig:
    """A named encoder schedule with optional field overrides (None = the preset's value).

    The architecture's :data:`ARCH_DEFAULTS` apply first (``arch="core"``: CoRe's loss and validation), the
    explicit overrides over them. Overriding ``epochs`` or ``lr`` keeps the preset's final learning rate
    ``lr * lr_gamma ** epochs``: the per-epoch decay is rescaled to reach it (unless ``lr_gamma`` is overridden
    too). A starting ``lr`` at or below that final rate stays constant (``lr_gamma`` 1): the schedule never
    raises the rate.
    """
    if name not in ENCODER_PRESETS:
        raise CoreppError(f"unknown encoder preset {name!r}; choose one of {sorted(ENCODER_PRESETS)}")
    base = ENCODER_PRESETS[name]
    given = {k: v for k, v in overrides.items() if v is not None}
    arch = given.get("arch", base.arch)
    if arch not in ARCH_DEFAULTS:
        raise CoreppError(f"unknown encoder architecture {arch!r}; choose one of {sorted(ARCH_DEFAULTS)}")
    given = {**ARCH_DEFAULTS[arch], **given}
    epochs, lr = given.get("epochs", base.epochs), given.get("lr", base.lr)
    if (epochs, lr) != (base.epochs, base.lr):
        final_lr = base.lr * base.lr_gamma ** base.epochs
        given.setdefault("lr_gamma", min(1.0, (final_lr / lr) ** (1.0 / epochs)))
    return replace(base, **given)
