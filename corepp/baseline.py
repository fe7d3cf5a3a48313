"""The paper's non-learned baseline: tuber volume by linear regression on the partial cloud's box dimensions.

From one frame's filtered partial cloud (the mask and the histogram depth filter already applied by
:func:`corepp.preprocess.preprocess_frame`, ``.filtered_depth_mm``), fit an oriented bounding box and
regress the water/mesh volume on its three sides (length ≥ width ≥ depth, mm). The paper reports RMSE
31.1 ml for this baseline on the 2023 test set (section 2.3.1, "The effect of the latent size on the 3D shape
completion result").

Box: the paper used Open3D's oriented bounding box, which is the PCA box of the cloud's convex hull
(``method="open3d"``, the default). ``"minimal"`` is Open3D's minimum-volume box (Jylänki), ``"pca"`` a
NumPy-only PCA box of the points themselves (no Open3D; more sensitive to uneven point density).

Features: the default ``"dims"`` is the paper's plain linear regression V = a·L + b·W + c·D + e.
``"product"`` regresses on the box volume L·W·D alone (V = a·LWD + e: a tuber is roughly an ellipsoid,
π/6 of its box), ``"dims_and_product"`` on both. All fits are ordinary least squares with an intercept.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from corepp.arrays import Float64Array, FloatArray, UInt16Array
from corepp.camera import Intrinsics, depth_to_points
from corepp.errors import CoreppError

__all__ = [
    "BoxMethod",
    "Features",
    "oriented_box_dims_mm",
    "partial_cloud_dims_mm",
    "VolumeRegression",
]

BoxMethod = Literal["open3d", "minimal", "pca"]
Features = Literal["dims", "product", "dims_and_product"]

_FORMAT = "corepp.volume_regression"
_VERSION = 1
_N_FEATURES = {"dims": 3, "product": 1, "dims_and_product": 4}


def oriented_box_dims_mm(points_m: FloatArray, *, method: BoxMethod = "open3d") -> tuple[float, float, float]:
    """Sides of an oriented bounding box of a point cloud, in mm, sorted descending (length, width, depth).

    Args:
        points_m: Nx3 points in metres (N ≥ 4, not all coplanar for the Open3D methods).
        method: ``"open3d"`` (the paper's: PCA of the convex hull), ``"minimal"`` (Open3D minimum-volume
            box) or ``"pca"`` (PCA of the points, NumPy only).

    Raises:
        CoreppError: on too few, non-finite or degenerate points.
    """
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CoreppError(f"points must be an Nx3 array, got shape {pts.shape}")
    if len(pts) < 4:
        raise CoreppError(f"an oriented box needs at least 4 points, got {len(pts)}")
    if not np.isfinite(pts).all():
        raise CoreppError("points contain NaN/inf")
    if method == "pca":
        centred = pts - pts.mean(axis=0)
        _, vecs = np.linalg.eigh(centred.T @ centred)
        proj = centred @ vecs
        extent = proj.max(axis=0) - proj.min(axis=0)
    elif method in ("open3d", "minimal"):
        import open3d as o3d

        vec = o3d.utility.Vector3dVector(pts)
        try:
            if method == "open3d":
                box = o3d.geometry.OrientedBoundingBox.create_from_points(vec, robust=False)
            else:
                box = o3d.geometry.OrientedBoundingBox.create_from_points_minimal(vec, robust=False)
        except RuntimeError as err:
            raise CoreppError(f"oriented bounding box failed on {len(pts)} points (degenerate cloud?): {err}") from err
        extent = np.asarray(box.extent, dtype=np.float64)
    else:
        raise CoreppError(f"unknown box method {method!r}: use 'open3d', 'minimal' or 'pca'")
    if not (np.isfinite(extent).all() and extent.min() > 0):
        raise CoreppError(f"degenerate oriented box (sides {extent.tolist()} m): are the points coplanar?")
    length, width, depth = sorted((float(e) * 1000.0 for e in extent), reverse=True)
    return length, width, depth


def partial_cloud_dims_mm(
    filtered_depth_mm: UInt16Array, intrinsics: Intrinsics, *, method: BoxMethod = "open3d"
) -> tuple[float, float, float]:
    """Box dimensions (mm, descending) of one frame's partial cloud.

    Args:
        filtered_depth_mm: HxW depth after the mask and the histogram depth filter, 0 elsewhere
            (``corepp.preprocess.preprocess_frame(...).filtered_depth_mm``).
        intrinsics: The camera that took the frame.
        method: See :func:`oriented_box_dims_mm`.

    Raises:
        CoreppError: when the image does not match the camera or holds fewer than 4 valid pixels.
    """
    depth = np.asarray(filtered_depth_mm)
    if depth.ndim == 2 and depth.shape != (intrinsics.height, intrinsics.width):
        raise CoreppError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]}, the camera is {intrinsics.width}x{intrinsics.height}"
        )
    points_m, _ = depth_to_points(depth, intrinsics)
    if len(points_m) < 4:
        raise CoreppError(f"partial cloud has {len(points_m)} valid depth pixels; need at least 4")
    return oriented_box_dims_mm(points_m, method=method)


def _design(dims_mm: FloatArray, features: Features) -> Float64Array:
    d = np.asarray(dims_mm, dtype=np.float64)
    if d.ndim == 1 and d.shape == (3,):
        d = d[None, :]
    if d.ndim != 2 or d.shape[1] != 3:
        raise CoreppError(f"dims_mm must be Nx3 (length, width, depth in mm), got shape {d.shape}")
    if not np.isfinite(d).all():
        raise CoreppError("dims_mm contain NaN/inf")
    if features == "dims":
        return d
    product_ml = (d[:, 0] * d[:, 1] * d[:, 2] / 1000.0)[:, None]  # mm³ -> ml, keeps the coefficient ~0.5
    if features == "product":
        return product_ml
    if features == "dims_and_product":
        return np.concatenate([d, product_ml], axis=1)
    raise CoreppError(f"unknown features {features!r}: use 'dims', 'product' or 'dims_and_product'")


@dataclass
class VolumeRegression:
    """Ordinary least-squares regression of volume (ml) on oriented-box dimensions (mm).

    Attributes:
        features: ``"dims"`` (the paper's: L, W, D), ``"product"`` (L·W·D in ml) or ``"dims_and_product"``.
        coef: One coefficient per feature (ml per mm for dims, dimensionless for the product in ml).
        intercept_ml: The intercept.
        n_train: How many samples it was fitted on.
        train_rmse_ml: RMSE on the training samples.
        box_method: The box the dimensions came from (recorded so predictions use the same).
    """

    features: Features = "dims"
    coef: list[float] = field(default_factory=list)
    intercept_ml: float = 0.0
    n_train: int = 0
    train_rmse_ml: float = float("nan")
    box_method: BoxMethod = "open3d"

    def __post_init__(self) -> None:
        if self.features not in _N_FEATURES:
            raise CoreppError(f"unknown features {self.features!r}: use 'dims', 'product' or 'dims_and_product'")

    @property
    def fitted(self) -> bool:
        """True once coefficients are set."""
        return len(self.coef) == _N_FEATURES[self.features]

    def fit(self, dims_mm: FloatArray, volume_ml: FloatArray) -> VolumeRegression:
        """Least-squares fit with an intercept; returns self.

        Args:
            dims_mm: Nx3 (length, width, depth) in mm.
            volume_ml: N target volumes in ml.
        """
        x = _design(dims_mm, self.features)
        y = np.asarray(volume_ml, dtype=np.float64).reshape(-1)
        if len(y) != len(x):
            raise CoreppError(f"{len(x)} dimension rows but {len(y)} volumes")
        if not np.isfinite(y).all():
            raise CoreppError("volume_ml contains NaN/inf")
        n_params = x.shape[1] + 1
        if len(y) < n_params:
            raise CoreppError(f"need at least {n_params} samples to fit {self.features!r}, got {len(y)}")
        a = np.concatenate([x, np.ones((len(x), 1))], axis=1)
        sol, _, rank, _ = np.linalg.lstsq(a, y, rcond=None)
        if rank < n_params:
            raise CoreppError(f"dimension features are collinear (rank {rank} < {n_params}): cannot fit")
        self.coef = [float(c) for c in sol[:-1]]
        self.intercept_ml = float(sol[-1])
        self.n_train = int(len(y))
        self.train_rmse_ml = float(np.sqrt(np.mean((a @ sol - y) ** 2)))
        return self

    def predict(self, dims_mm: FloatArray) -> Float64Array:
        """Predicted volumes (ml), ``(N,)``: one per row of the ``(N, 3)`` ``dims_mm`` (a single ``(3,)`` row gives
        a length-1 array)."""
        if not self.fitted:
            raise CoreppError("VolumeRegression is not fitted (call fit() or load())")
        x = _design(dims_mm, self.features)
        return x @ np.asarray(self.coef) + self.intercept_ml

    def to_dict(self) -> dict[str, object]:
        """JSON-serialisable form with a small manifest (format, version, units)."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "features": self.features,
            "box_method": self.box_method,
            "coef": list(self.coef),
            "intercept_ml": self.intercept_ml,
            "n_train": self.n_train,
            "train_rmse_ml": None if math.isnan(self.train_rmse_ml) else self.train_rmse_ml,
            "units": {"dims": "mm (length >= width >= depth)", "volume": "ml", "product_feature": "ml (L*W*D/1000)"},
        }

    @classmethod
    def from_dict(cls, doc: object, *, path: str | Path | None = None) -> VolumeRegression:
        """Inverse of :meth:`to_dict`; raises CoreppError (naming ``path``) on anything malformed."""
        if not isinstance(doc, dict):
            raise CoreppError("volume regression file is not a JSON object", path=path)
        if doc.get("format") != _FORMAT:
            raise CoreppError(f"not a volume regression file (format={doc.get('format')!r})", path=path)
        if doc.get("version") != _VERSION:
            raise CoreppError(f"unsupported volume regression version {doc.get('version')!r}", path=path)
        features = doc.get("features")
        if features not in _N_FEATURES:
            raise CoreppError(f"unknown features {features!r}", path=path)
        box_method = doc.get("box_method", "open3d")
        if box_method not in ("open3d", "minimal", "pca"):
            raise CoreppError(f"unknown box method {box_method!r}", path=path)
        try:
            coef = [float(c) for c in doc["coef"]]
            intercept = float(doc["intercept_ml"])
            n_train = int(doc.get("n_train", 0))
            rmse = doc.get("train_rmse_ml")
            rmse = float("nan") if rmse is None else float(rmse)
        except (KeyError, TypeError, ValueError) as err:
            raise CoreppError(f"malformed volume regression ({err!r})", path=path) from err
        if len(coef) != _N_FEATURES[features]:
            raise CoreppError(
                f"{len(coef)} coefficients for features {features!r}, expected {_N_FEATURES[features]}", path=path
            )
        if not all(math.isfinite(c) for c in coef + [intercept]):
            raise CoreppError("coefficients are not finite", path=path)
        return cls(features=features, coef=coef, intercept_ml=intercept, n_train=n_train,
                   train_rmse_ml=rmse, box_method=box_method)

    def save(self, path: str | Path) -> Path:
        """Write the fitted model as JSON (beside the network weights); returns the path."""
        if not self.fitted:
            raise CoreppError("refusing to save an unfitted VolumeRegression", path=path)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> VolumeRegression:
        """Read a model written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise CoreppError("volume regression file is missing", path=path)
        try:
            doc = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise CoreppError(f"volume regression file is not valid JSON ({err})", path=path) from err
        return cls.from_dict(doc, path=path)
