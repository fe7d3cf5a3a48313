"""The one inference entry point: frame(s) in, latent + watertight mesh + volume + timings out.

``corepp evaluate``, ``corepp complete``, the benchmark and the viewer go through :class:`Completer`; it decodes
with a :class:`corepp.decode.Decoding` (built once, from the decoder's manifest), the decode path the training
stages validate with, so a number in a table, a training log and a mesh in the browser come from the same code.

Methods:
    ``corepp``   CoRe++ encoder -> latent -> decoder -> mesh (paper: ``hull`` meshing).
    ``core``     CoRe encoder (no depth filter, depth in metres) -> latent -> decoder (paper: ``mcubes``).
    ``deepsdf``  latent + pose fitted to the filtered partial cloud with the decoder frozen, from CoRe++'s
                 latent for the frame, with the belt plane as a constraint (:mod:`corepp.cloud_fit`, the fit
                 ``corepp complete-cloud`` runs; seconds per frame).
    ``linear``   the oriented-box linear regression on the filtered partial cloud (no mesh).

Meshes are in metres in the ground truth's canonical frame (centred at its centroid, principal axes along
x, y, z), the frame the decoder was trained in. Failures never raise out of :meth:`Completer.complete`
for bad frames: the :class:`Completion` carries ``status="failed"`` and the reason, so batches go on.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch
import trimesh

from corepp import data, layout, models, weights
from corepp.accel import Dtype, resolve_dtype
from corepp.baseline import VolumeRegression, partial_cloud_dims_mm
from corepp.camera import Intrinsics, depth_to_points
from corepp.cli_config import cli
from corepp.cloud_fit import CloudFitConfig, fit_partial_cloud, shipped_latent_prior
from corepp.config_io import Migration, Moved
from corepp.decode import Decoded, Decoding
from corepp.errors import CoreppError
from corepp.meshing import MeshMode, StarConfig
from corepp.models import encode
from corepp.plausibility import check_frame
from corepp.preprocess import PreprocessConfig, Preprocessed, check_belt_depth_mm, preprocess_frame
from corepp.records import Frame, FrameImages
from corepp.stream import LOAD_THREADS
from corepp.volume_head import VolumeHead, load_volume_head

Method = Literal["corepp", "core", "deepsdf", "linear"]
VolumeSource = Literal["mesh", "head"]
VOLUME_SOURCES: tuple[str, ...] = ("mesh", "head")
METHODS: tuple[str, ...] = ("corepp", "core", "deepsdf", "linear")
#: Each method's published mesher (paper, Sec. 2.3; CoRe's reference code): ``--meshing paper``.
PAPER_MESHING: dict[str, MeshMode] = {"corepp": "hull", "core": "mcubes", "deepsdf": "mcubes"}
#: A mesher, or ``paper``: each method's own published one (:meth:`CompleterConfig.with_paper_meshing`).
Meshing = Literal["star", "hull", "mcubes", "adaptive", "paper"]
STAGES = ("load", "preprocess", "encoder", "decoder", "meshing", "volume")
log = logging.getLogger(__name__)


def _star_for_null_meshing(doc: dict[str, Any]) -> dict[str, Any]:
    """Settings files written while ``meshing`` was optional stored the default star mesher as ``null``."""
    return {**doc, "meshing": "star"} if "meshing" in doc and doc["meshing"] is None else doc


@dataclass(frozen=True)
class CompleterConfig:
    """How to complete a frame: the one declaration of the completion settings, nested in
    :class:`corepp.evaluate.EvaluateConfig` and :class:`corepp.predict.PredictConfig` (their ``--meshing``,
    ``--dtype``, ``--volume``, ``--belt-depth-mm``, ``--fit-iterations`` and ``--fit-seed`` are these fields,
    flattened by :mod:`corepp.cli_config`).

    Attributes:
        method: See the module docstring. Where a config runs several methods, each gets this config through
            :meth:`for_method`.
        meshing: Mesher; ``star`` (ours, the default: one root per ray from the cube centre, ≈10x fewer decoder
            queries than the 20³ grid, Lebedev-quadrature volume, watertight by construction; falls back to
            ``adaptive`` where the shape is not star-shaped). ``adaptive`` is the grid mesher that keeps
            concavities. ``paper`` (:meth:`with_paper_meshing`) is each method's published mesher
            (:data:`PAPER_MESHING`); :attr:`mesh_mode` names the mesher that runs.
        dtype: ``bfloat16`` runs the networks under CPU/CUDA autocast (several times faster on AMX CPUs,
            slower on CPUs without native bf16); ``auto`` picks bf16 only where it is native
            (:mod:`corepp.accel`); the resolved value is the completer's ``dtype``.
        mesh_resolution: ``(coarse, target)`` grid of the ``adaptive`` mesher; None = its defaults (16 -> 64).
            The viewer's interactive path and the bench's ``adaptive-32`` use ``(8, 32)``.
        star_mesh_subdivisions: Icosphere subdivisions of the ``star`` display mesh; None = the mesher's
            default (4: 2,562 vertices, 5,120 triangles). Only the drawn mesh changes: the volume is the Lebedev
            quadrature's and the mesh is scaled to enclose exactly it. The viewer's latent tab uses 3 (1,280
            triangles), since a browser without a GPU draws a scene at a cost proportional to its triangles.
        cloud_fit: The ``deepsdf`` fit (:class:`corepp.cloud_fit.CloudFitConfig`; its ``dtype`` is replaced by
            the completer's). With ``encoder_start`` the CoRe++ encoder is loaded too, for the start latent.
        device: ``"cpu"``, ``"cuda"``; None = CUDA when present.
        belt_depth_mm: The belt's depth (mm) for belt-relative depth normalisation where frames show no belt;
            None = estimated per frame (:func:`corepp.preprocess.preprocess_frame`).
        volume: Where the volume comes from: ``mesh`` (the mesher's watertight mesh, signed tetrahedra) or
            ``head`` (:mod:`corepp.volume_head`: a small MLP fitted to this decoder's mesher, ≈0.04 MFLOP
            instead of ≈520 decoder queries x 3.67 MFLOP; its error against the mesher is in its manifest).
            The linear regression has no latent: :meth:`for_method` gives it ``mesh``.
        build_mesh: Whether completions carry a mesh; None = only when the volume comes from it. With
            ``volume="head"`` a mesh is built only when asked (``--out``, the viewer, evaluation's Chamfer),
            and then :attr:`Completion.volume_mesh_ml` holds the mesher's volume beside the head's.
    """

    MIGRATIONS: ClassVar[tuple[Migration, ...]] = (_star_for_null_meshing,)

    method: Method = field(default="corepp", metadata=cli(
        "corepp (CoRe++), core (CoRe), deepsdf (latent + pose fit to the partial cloud from CoRe++'s latent; "
        "seconds) or linear (box regression)"))
    meshing: Meshing = field(default="star", metadata=cli(
        "mesher of the neural methods (default star: rays from the centre, adaptive grid fallback where not "
        "star-shaped; 'paper' = each method's published one: hull for CoRe++, mcubes for CoRe and DeepSDF)"))
    dtype: Dtype = field(default="float32", metadata=cli(
        "network precision; auto = bfloat16 only where this machine computes it natively"))
    mesh_resolution: tuple[int, int] | None = field(default=None, metadata=cli(skip=True))
    star_mesh_subdivisions: int | None = field(default=None, metadata=cli(skip=True))
    cloud_fit: CloudFitConfig = field(default=CloudFitConfig(), metadata=cli(
        "DeepSDF row:", prefix="fit-", only=("max_iterations", "seed")))
    device: str | None = field(default=None, metadata=cli(skip=True))
    belt_depth_mm: float | None = field(default=None, metadata=cli(
        "belt depth for belt-relative depth normalisation where the frame shows no belt (default: estimated)"))
    volume: VolumeSource = field(default="mesh", metadata=cli(
        "mesh: the mesher's watertight mesh; head: the volume head fitted to the decoder (a mesh is then built "
        "only where one is needed: evaluate's Chamfer/F-score, complete's --out)"))
    build_mesh: bool | None = field(default=None, metadata=cli(skip=True))

    def __post_init__(self) -> None:
        if self.volume not in VOLUME_SOURCES:
            raise CoreppError(f"unknown volume source {self.volume!r}; choose one of {', '.join(VOLUME_SOURCES)}")
        check_belt_depth_mm(self.belt_depth_mm, name="--belt-depth-mm")

    @property
    def mesh_mode(self) -> MeshMode:
        """The mesher that runs: ``meshing``, or the method's published one for ``paper``."""
        if self.meshing == "paper":
            return PAPER_MESHING.get(self.method, "adaptive")
        return self.meshing

    @property
    def meshes(self) -> bool:
        """Whether completions are meshed (see ``build_mesh``)."""
        return self.volume == "mesh" if self.build_mesh is None else bool(self.build_mesh)

    @property
    def mesh_overrides(self) -> dict[str, Any]:
        """The :class:`corepp.meshing.MeshingConfig` fields this config sets beyond the mode."""
        out: dict[str, Any] = {}
        if self.mesh_resolution is not None:
            coarse, target = self.mesh_resolution
            out.update(coarse_resolution=int(coarse), target_resolution=int(target))
        if self.star_mesh_subdivisions is not None:
            out["star"] = StarConfig(mesh_subdivisions=int(self.star_mesh_subdivisions))
        return out

    def with_paper_meshing(self) -> CompleterConfig:
        """This config with each method's published mesher (``--meshing paper``: hull for CoRe++, marching
        cubes for CoRe and DeepSDF), every other setting kept: a transform, so ``--meshing paper --volume head``
        or ``--dtype bfloat16`` are honoured rather than reset."""
        return replace(self, meshing="paper")

    def for_method(self, method: Method) -> CompleterConfig:
        """This config for ``method``, every other setting kept, except that the linear regression's volume is
        always ``mesh`` (it has no latent for the head; the one place that rule is written)."""
        return replace(self, method=method, volume="mesh" if method == "linear" else self.volume)


#: How a config that nests :class:`CompleterConfig` as ``completion`` reads its files from before the nesting
#: (``corepp evaluate``'s config.json, ``corepp predict``'s predict.json): the flat keys move in.
COMPLETION_MOVED: tuple[Moved, ...] = tuple(
    Moved(old, f"completion.{new}", why="the completion settings are declared once, in CompleterConfig")
    for old, new in (("meshing", "meshing"), ("dtype", "dtype"), ("volume", "volume"),
                     ("belt_depth_mm", "belt_depth_mm"), ("fit_iterations", "cloud_fit.max_iterations"),
                     ("fit_seed", "cloud_fit.seed")))


@dataclass
class Completion:
    """The result of completing one frame.

    Attributes:
        name: ``<tuber>_<NNN>`` of the frame (or "" for raw images).
        method: The method used.
        status: ``"ok"`` or ``"failed"``.
        reason: Why it failed (or warnings of a success, e.g. a downscaled crop).
        latent: (L,) float32, or None (``linear`` / failure before the encoder).
        mesh: Watertight trimesh in metres (canonical frame), or None.
        volume_ml: Predicted volume, or None when failed (from the mesh or the volume head, see
            :attr:`CompleterConfig.volume`).
        volume_mesh_ml: The mesher's volume where a mesh was built (equal to ``volume_ml`` for
            ``volume="mesh"``); None otherwise.
        volume_head_ml: The volume head's volume (``volume="head"``); None otherwise.
        timings_ms: Per-stage wall time: load (reading and decoding the files; a batch's share), preprocess,
            encoder, decoder, meshing, volume, total.
        n_queries: Decoder queries made by the mesher.
        pose_mesh_to_camera: ``deepsdf`` only: the fitted 4x4 pose of the mesh in the camera frame.
        warnings: Non-fatal notes from preprocessing and meshing.
    """

    name: str
    method: str
    status: Literal["ok", "failed"] = "failed"
    reason: str = ""
    latent: np.ndarray | None = None
    mesh: trimesh.Trimesh | None = None
    volume_ml: float | None = None
    volume_mesh_ml: float | None = None
    volume_head_ml: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    n_queries: int = 0
    pose_mesh_to_camera: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass
class LoadedFrame:
    """A frame's decoded images, or why they could not be read (``error``), and the time it took.

    Loading (PNG decoding, ≈36 ms of one core per 1280x720 RGBA + 16-bit depth frame) is done apart from
    completion so that a stream of frames can decode the next batch while the networks run on this one
    (:func:`corepp.stream.prefetch_batches`); :meth:`Completer.complete_batch` takes these as they are.
    """

    name: str
    images: FrameImages | None
    intrinsics: Intrinsics
    error: str = ""
    load_ms: float = 0.0


def load_frame(item: Frame | tuple[FrameImages, Intrinsics] | LoadedFrame) -> LoadedFrame:
    """Read and check one frame's files; a bad file becomes ``error`` (naming it), never an exception."""
    if isinstance(item, LoadedFrame):
        return item
    t = time.perf_counter()
    if isinstance(item, Frame):
        try:
            return LoadedFrame(item.name, item.load(), item.intrinsics, load_ms=(time.perf_counter() - t) * 1000)
        except CoreppError as err:
            return LoadedFrame(item.name, None, item.intrinsics, str(err), load_ms=(time.perf_counter() - t) * 1000)
    images, intrinsics = item
    return LoadedFrame("", images, intrinsics)


@dataclass
class Prepared:
    """A frame read and preprocessed for one method: what a CPU worker hands to a model worker.

    Splitting :meth:`Completer.complete_batch` here lets a distributed engine (:mod:`corepp.engine`) decode
    images and preprocess on CPU workers and keep the models on a pool of model workers, with the same code
    and numbers as the in-process path.

    Attributes:
        completion: The result so far: the ``load`` and ``preprocess`` timings, and the failure reason when
            the frame cannot reach the networks (unreadable, implausible, preprocessing failed).
        preprocessed: The networks' input (:class:`corepp.preprocess.Preprocessed`), None on failure.
        intrinsics: The frame's camera (the linear baseline measures the partial cloud with it).
    """

    completion: Completion
    preprocessed: Preprocessed | None
    intrinsics: Intrinsics


def load_batch(items: Sequence[Frame | tuple[FrameImages, Intrinsics] | LoadedFrame]
               ) -> tuple[list[LoadedFrame], list[float]]:
    """Read the frames of a batch (in threads; frames loaded already are taken as they are): the loaded frames
    and the load time each completion reports (a loaded frame's own, else a share of the threaded reads)."""
    t = time.perf_counter()
    to_load = sum(not isinstance(item, LoadedFrame) for item in items)
    if to_load > 1 and LOAD_THREADS > 1:
        with ThreadPoolExecutor(min(LOAD_THREADS, to_load)) as pool:
            inputs = list(pool.map(load_frame, items))
    else:
        inputs = [load_frame(item) for item in items]
    share_ms = (time.perf_counter() - t) * 1000 / max(1, to_load)  # wall time of the threaded reads, shared
    return inputs, [inp.load_ms if isinstance(item, LoadedFrame) else share_ms for item, inp in zip(items, inputs)]


def prepare_inputs(inputs: Sequence[LoadedFrame], load_ms: Sequence[float], *, method: str,
                   preprocess_config: PreprocessConfig, belt_depth_mm: float | None) -> list[Prepared]:
    """Check and preprocess loaded frames for ``method`` (no model needed: a CPU worker can run it)."""
    out = []
    for inp, ms in zip(inputs, load_ms):
        r = Completion(name=inp.name, method=method, timings_ms={"load": ms})
        prepared = Prepared(r, None, inp.intrinsics)
        out.append(prepared)
        if inp.error:
            r.reason = inp.error
            continue
        images = inp.images
        assert images is not None  # load_frame leaves images out only with an error
        # One check of every input for every method: preprocessing would accept a speck or two tubers and each
        # method return a confident wrong volume (corepp.plausibility).
        verdict = check_frame(images.rgb, images.depth_mm, images.mask, inp.intrinsics)
        for warning in verdict.warnings:
            log.warning("%s: %s", inp.name or "frame", warning)
        if not verdict.ok:
            r.reason = verdict.problem
            continue
        r.warnings += verdict.warnings
        t = time.perf_counter()
        try:
            prepared.preprocessed = preprocess_frame(images.rgb, images.depth_mm, verdict.mask,
                                                     config=preprocess_config, belt_depth_mm=belt_depth_mm)
            r.warnings += list(prepared.preprocessed.warnings)
        except CoreppError as err:
            r.reason = f"preprocess: {err}"
        r.timings_ms["preprocess"] = (time.perf_counter() - t) * 1000
    return out


def preprocess_config_for(config: CompleterConfig, *, encoder_path: str | Path | None = None) -> PreprocessConfig:
    """The preprocessing a completer of ``config`` applies: the one its encoder was trained with (from the
    encoder's manifest; no model is loaded), else the method's default variant. ``deepsdf`` fits the cloud of
    CoRe++'s preprocessing (and starts from its encoder's latent), so it preprocesses as CoRe++ does."""
    arch = "corepp" if config.method == "deepsdf" else config.method
    default = PreprocessConfig(variant="core" if arch == "core" else "corepp")
    if arch not in ("corepp", "core"):
        return default
    path = encoder_path or weights.default_paths()[f"encoder_{arch}"]
    manifest = weights.read_manifest(path)
    if "preprocess" not in manifest:
        return default
    return PreprocessConfig.from_dict(manifest["preprocess"], path=weights.model_paths(path)[1])


class Completer:
    """Completes frames with one method; models are loaded once and shared (thread-safe for inference).

    Args:
        config: Method, mesher, precision, device.
        decoder_path, encoder_path, baseline_path: Weights (path stems without suffix); default: the shipped
            ones in ``corepp/assets/`` (see :func:`corepp.weights.default_paths`).
        volume_head_path: The volume head (``volume="head"``); default ``corepp/assets/volume_head``. It must
            have been fitted to this decoder (its manifest records the decoder's sha256).
    """

    def __init__(
        self,
        config: CompleterConfig = CompleterConfig(),
        *,
        decoder_path: str | Path | None = None,
        encoder_path: str | Path | None = None,
        baseline_path: str | Path | None = None,
        volume_head_path: str | Path | None = None,
    ) -> None:
        if config.method not in METHODS:
            raise CoreppError(f"unknown method {config.method!r}; choose one of {', '.join(METHODS)}")
        self.config = config
        self.device = torch.device(config.device) if config.device else models.default_device()
        self.dtype = resolve_dtype(config.dtype, self.device)
        paths = weights.default_paths()
        #: The decoder with its cube, clamp and mesher (None for ``linear``, which has no decoder).
        self.decoding: Decoding | None = None
        self.encoder: torch.nn.Module | None = None
        self.baseline: VolumeRegression | None = None
        self.volume_head: VolumeHead | None = None
        self.volume_head_manifest: dict = {}
        self.preprocess_config = PreprocessConfig(variant="core" if config.method == "core" else "corepp")
        if config.method == "linear":
            self.baseline = VolumeRegression.load(Path(baseline_path or weights.assets_dir() / "baseline.json"))
            return
        self.decoding = Decoding.load(decoder_path or paths["decoder"], device=self.device, meshing=config.mesh_mode,
                                      dtype=self.dtype, **config.mesh_overrides)
        manifest = self.decoding.manifest
        if config.volume == "head":
            head_path = volume_head_path or weights.assets_dir() / "volume_head"
            try:
                self.volume_head, self.volume_head_manifest = load_volume_head(head_path, decoder_manifest=manifest)
            except CoreppError as e:  # a completion can measure its mesh instead; training cannot, so not said there
                raise CoreppError(f"{e.problem}; or use --volume mesh", path=e.path) from e
        self.latent_prior: tuple[np.ndarray, np.ndarray] | None = None
        if config.method == "deepsdf":
            self.latent_prior = shipped_latent_prior(manifest, volume_head_path)
        # The deepsdf fit starts from CoRe++'s latent for the frame: it needs CoRe++'s encoder and preprocessing.
        arch = "corepp" if config.method == "deepsdf" else config.method
        if config.method in ("corepp", "core") or (config.method == "deepsdf" and config.cloud_fit.encoder_start):
            enc_path = encoder_path or paths[f"encoder_{arch}"]
            self.encoder, enc_manifest = weights.load_model(
                enc_path, expect_architecture=f"{arch}-encoder", expect_latent_size=self.decoding.decoder.latent_size
            )
            # NHWC convolutions (oneDNN): 1.65x (float32) and 3x (bf16) faster encoder here, same latents to 1e-7.
            # (Module.to takes memory_format at run time; torch's stubs leave it out.)
            self.encoder.to(self.device).to(memory_format=torch.channels_last).eval()  # type: ignore[call-overload]
        self.preprocess_config = preprocess_config_for(config, encoder_path=encoder_path)

    # ------------------------------------------------------------------ decoding (shared with the viewer)
    def decode(self, latent: np.ndarray, *, meshing: MeshMode | None = None) -> Decoded:
        """Mesh one latent and measure its volume (:meth:`corepp.decode.Decoding.decode_one`); ``meshing`` picks
        another mesher than the completer's (set up for this decoder's clamp, at its default resolution)."""
        decoding = self._decoding()
        return (decoding if meshing is None else decoding.with_meshing(meshing)).decode_one(latent)

    def _decoding(self) -> Decoding:
        if self.decoding is None:
            raise CoreppError(f"method {self.config.method!r} has no decoder")
        return self.decoding

    # ------------------------------------------------------------------ frames
    def complete(self, item: Frame | tuple[FrameImages, Intrinsics] | LoadedFrame, *,
                 mesh: bool | None = None) -> Completion:
        """Complete one frame (a :class:`Frame`, ``(FrameImages, Intrinsics)`` or :class:`LoadedFrame`);
        ``mesh`` as in :meth:`complete_batch`."""
        return self.complete_batch([item], mesh=mesh)[0]

    def complete_batch(self, items: Sequence[Frame | tuple[FrameImages, Intrinsics] | LoadedFrame], *,
                       mesh: bool | None = None) -> list[Completion]:
        """Complete many frames: the encoder runs once on the whole batch; with ``star`` the mesher solves all
        frames' rays together (one decoder call per solver step, :func:`corepp.meshing.mesh_sdf_batch`);
        with ``volume="head"`` the head answers all frames in one call.

        Args:
            items: Frames, ``(FrameImages, Intrinsics)`` pairs, or frames loaded already (:func:`load_frame`;
                their own load time is reported, e.g. when a stream decoded them ahead).
            mesh: Build meshes; None = :attr:`CompleterConfig.meshes` (with the head: only when asked).
        """
        return self.complete_prepared(self.prepare(items), mesh=mesh)

    def prepare(self, items: Sequence[Frame | tuple[FrameImages, Intrinsics] | LoadedFrame]) -> list[Prepared]:
        """The CPU half of :meth:`complete_batch`: read, check and preprocess (see :class:`Prepared`)."""
        inputs, load_ms = load_batch(items)
        return prepare_inputs(inputs, load_ms, method=self.config.method, preprocess_config=self.preprocess_config,
                              belt_depth_mm=self.config.belt_depth_mm)

    def complete_prepared(self, prepared: Sequence[Prepared], *, mesh: bool | None = None) -> list[Completion]:
        """The model half of :meth:`complete_batch`: encoder, decoder, mesher or head on prepared frames."""
        method = self.config.method
        results = [p.completion for p in prepared]
        pre = [p.preprocessed for p in prepared]
        intrinsics = [p.intrinsics for p in prepared]
        ready = [i for i, p in enumerate(pre) if p is not None]
        if self.encoder is not None and ready:
            self._encode(results, [pre[i] for i in ready], ready)
        for i in ready:
            r = results[i]
            if method == "linear":
                self._linear(r, pre[i], intrinsics[i])
            elif method == "deepsdf":
                self._deepsdf(r, pre[i], intrinsics[i])
        if method != "linear":
            decoded = [results[i] for i in ready if results[i].latent is not None]
            build = self.config.meshes if mesh is None else bool(mesh)
            if self.config.volume == "head" and decoded:
                assert self.volume_head is not None  # loaded in __init__ for volume="head"
                _head_volumes(self.volume_head, self.volume_head_manifest, decoded)
            if build and decoded:
                self._mesh_all(decoded)
        for r in results:
            for stage in STAGES:
                r.timings_ms.setdefault(stage, 0.0)
            r.timings_ms["total"] = sum(r.timings_ms[s] for s in STAGES)
            if r.ok and r.warnings and not r.reason:
                r.reason = "; ".join(r.warnings)
        return results

    def _mesh_all(self, results: list[Completion]) -> None:
        """Mesh the latents of ``results``: all together for ``star`` (one decoder call per solver step for
        the rays of all frames), one after another for the grid meshers. Decoder and meshing times of a
        batch are shared equally among its frames."""
        for r, d in zip(results, self._decoding().decode(np.stack(_latents(results)))):
            timer = d.timings_ms
            if self.config.volume == "head":
                del timer["volume"]  # the volume stage is the head's
            r.timings_ms.update(timer)
            r.mesh, r.volume_mesh_ml, r.n_queries = d.mesh, d.volume_ml, d.n_queries
            if self.config.volume == "mesh":
                r.volume_ml = d.volume_ml
                if not d.ok:
                    r.reason = d.reason
                    continue
                r.status = "ok"
            if d.reason and d.ok:
                r.warnings.append(d.reason)
            elif d.reason:  # the head gave the volume; the mesh for looking at failed
                r.warnings.append(f"mesh: {d.reason}")

    def _encode(self, results: list[Completion], pres: list, idx: list[int]) -> None:
        batch = np.stack([p.tensor for p in pres]).astype(np.float32)
        t = time.perf_counter()
        assert self.encoder is not None  # loaded in __init__ for the encoder methods
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == "bfloat16"):
            latents = encode(self.encoder, batch, batch=len(batch))
        per_frame = (time.perf_counter() - t) * 1000 / len(idx)
        for i, z in zip(idx, latents):
            results[i].latent = np.asarray(z, dtype=np.float32)
            results[i].timings_ms["encoder"] = per_frame

    def _partial_cloud(self, pre, intrinsics: Intrinsics) -> np.ndarray:
        points_m, _ = depth_to_points(pre.filtered_depth_mm, intrinsics)
        return points_m

    def _linear(self, r: Completion, pre, intrinsics: Intrinsics) -> None:
        assert self.baseline is not None  # loaded in __init__ for method="linear"
        t = time.perf_counter()
        try:
            dims = partial_cloud_dims_mm(pre.filtered_depth_mm, intrinsics)
            r.volume_ml = float(self.baseline.predict(np.asarray(dims, dtype=np.float64)[None])[0])
            r.status = "ok"
        except CoreppError as err:
            r.reason = f"linear: {err}"
        r.timings_ms["volume"] = (time.perf_counter() - t) * 1000

    def _deepsdf(self, r: Completion, pre, intrinsics: Intrinsics) -> None:
        """Fit latent and pose to the frame's filtered partial cloud (:func:`corepp.cloud_fit.fit_partial_cloud`),
        from CoRe++'s latent (already in ``r.latent`` with ``encoder_start``) and on the frame's belt plane."""
        t = time.perf_counter()
        start, r.latent = r.latent, None
        belt_m = pre.belt_mm / 1000.0 if pre.belt_mm is not None else None
        try:
            fit = fit_partial_cloud(self._decoding().decoder, self._partial_cloud(pre, intrinsics),
                                    config=replace(self.config.cloud_fit, dtype=self.dtype),
                                    latent_prior=self.latent_prior, start_latent=start, belt_depth_m=belt_m)
            r.latent, r.pose_mesh_to_camera = fit.latent, fit.pose_mesh_to_camera
        except CoreppError as err:
            r.reason = f"deepsdf: {err}"
        # The fit stands in for the encoder (its time includes the encoder's, where it started from it).
        r.timings_ms["encoder"] = r.timings_ms.get("encoder", 0.0) + (time.perf_counter() - t) * 1000


def _head_volumes(head: VolumeHead, manifest: dict, results: list[Completion]) -> None:
    """Volumes of all ``results`` from the volume ``head`` (``manifest``: its manifest, with the range it was
    fitted on), in one call (its time is the ``volume`` stage)."""
    t = time.perf_counter()
    volumes = head.predict_ml(np.stack(_latents(results)))
    per_frame = (time.perf_counter() - t) * 1000 / len(results)
    lo, hi = manifest.get("volume_range_ml", (0.0, math.inf))
    for r, v in zip(results, volumes):
        r.timings_ms["volume"] = per_frame
        if not math.isfinite(float(v)) or v <= 0:
            r.reason = f"volume head returned {v}"
            continue
        r.volume_ml = r.volume_head_ml = float(v)
        r.status = "ok"
        if not lo <= v <= hi:
            r.warnings.append(f"volume head extrapolates: {v:.0f} ml is outside the {lo:.0f}-{hi:.0f} ml it was "
                              "fitted on (--volume mesh measures it)")


def _latents(results: Sequence[Completion]) -> list[np.ndarray]:
    """The latents of ``results`` (the callers pass only completions that have one)."""
    out = []
    for r in results:
        assert r.latent is not None
        out.append(r.latent)
    return out


def frames_of_rgb(rgb: Path) -> list[Frame]:
    """The frame of ``<dataset>/1_rgbd/1_image/<id>/<id>_rgb_<NNN>.png`` (a one-item list), or a CoreppError
    naming the file: not such a name, not a file, not inside a dataset, or not in its dataset."""
    m = layout.RGB_PATTERN.match(rgb.name)
    if not m:
        raise CoreppError("expected a file named <id>_rgb_<NNN>.png", path=rgb)
    if not rgb.is_file():
        raise CoreppError("file does not exist" if not rgb.exists() else "is not a file", path=rgb)
    parents = rgb.resolve().parents
    layout_hint = "expected it at <dataset>/1_rgbd/1_image/<id>/<id>_rgb_<NNN>.png"
    if len(parents) < 4:
        raise CoreppError(f"not inside a dataset: {layout_hint}", path=rgb)
    root = parents[3]
    try:
        data.detect_layout(root)
    except CoreppError as err:  # the layout message lists every expected path: keep its first line only
        first = str(err).splitlines()[0]
        raise CoreppError(f"not inside a dataset ({layout_hint}; {first})", path=rgb) from err
    # Inside a dataset, a problem with one of its tables (intrinsics, ground_truth.csv) is said as
    # `corepp evaluate` and `corepp predict` say it, naming that file.
    ds = data.open_dataset(root)
    frames = [f for f in ds.frames(tuber_id=m["id"]) if f.frame_key == m["key"]]
    if not frames:
        raise CoreppError(f"frame {m['key']} of tuber {m['id']} is not in the dataset at {root}", path=rgb)
    return frames
