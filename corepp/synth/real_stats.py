"""Real 3DPotatoTwin tuber statistics (2023 season, 339 SfM meshes; 2025 season, 230 Kitahime meshes of the
public mesh-trait table), embedded so the package never reads the project documents at run time; quantile
levels 5/25/50/75/95 %.

Axis lengths are the extents of the mesh along its principal axes (cm), volume in ml, aspect = major/minor,
sphericity = pi^(1/3) (6V)^(2/3) / area, convexity = volume / convex-hull volume.
"""

from __future__ import annotations

QUANTILE_LEVELS: tuple[float, ...] = (0.05, 0.25, 0.50, 0.75, 0.95)

METRICS: tuple[str, ...] = (
    "major_cm", "middle_cm", "minor_cm", "volume_ml", "aspect", "sphericity", "convexity",
)

# Relative tolerance (fraction) for size-like metrics, absolute tolerance for the [0, 1] shape metrics.
RELATIVE_TOLERANCE: dict[str, float] = {
    "major_cm": 0.10, "middle_cm": 0.10, "minor_cm": 0.10, "volume_ml": 0.10, "aspect": 0.10,
}
ABSOLUTE_TOLERANCE: dict[str, float] = {"sphericity": 0.01, "convexity": 0.01}

REAL_STATS: dict[str, dict[str, tuple[float, ...]]] = {
    "Sayaka": {
        "major_cm": (5.7, 6.8, 7.9, 9.3, 11.2),
        "middle_cm": (4.6, 5.2, 5.9, 6.5, 7.6),
        "minor_cm": (4.4, 5.2, 6.0, 6.7, 7.8),
        "volume_ml": (60, 95, 141, 208, 300),
        "aspect": (1.19, 1.32, 1.40, 1.50, 1.66),
        "sphericity": (0.927, 0.948, 0.959, 0.967, 0.978),
        "convexity": (0.972, 0.984, 0.988, 0.991, 0.993),
    },
    "Kitahime": {
        "major_cm": (6.2, 6.4, 7.1, 8.4, 9.4),
        "middle_cm": (5.1, 5.7, 6.3, 6.8, 7.7),
        "minor_cm": (5.5, 5.7, 6.2, 6.9, 7.5),
        "volume_ml": (92, 107, 130, 213, 246),
        "aspect": (1.10, 1.16, 1.21, 1.28, 1.38),
        "sphericity": (0.943, 0.962, 0.965, 0.969, 0.977),
        "convexity": (0.973, 0.978, 0.984, 0.987, 0.988),
    },
    "Corolle": {
        "major_cm": (6.7, 7.5, 8.7, 9.4, 11.5),
        "middle_cm": (3.9, 4.2, 4.8, 5.8, 6.7),
        "minor_cm": (3.9, 4.4, 5.0, 5.5, 6.6),
        "volume_ml": (52, 65, 103, 142, 206),
        "aspect": (1.55, 1.71, 1.78, 1.89, 2.01),
        "sphericity": (0.884, 0.910, 0.919, 0.934, 0.946),
        "convexity": (0.962, 0.970, 0.979, 0.987, 0.991),
    },
}

# Calipered dimensions, mm (mean, sd) of x1_length / x2_width / x3_depth in ground_truth.csv.
CALIPER_MM: dict[str, tuple[tuple[float, float], ...]] = {
    "Sayaka": ((76, 17), (63, 11), (52, 8)),
    "Kitahime": ((67, 12), (67, 9), (56, 7)),
    "Corolle": ((85, 17), (49, 8), (43, 6)),
}

DENSITY_G_PER_ML = 1.07

# Smallest and largest real mesh volume per cultivar (ml); no real tuber is larger than 458 ml.
MIN_VOLUME_ML: dict[str, float] = {"Sayaka": 34.0, "Kitahime": 86.0, "Corolle": 49.0}
MAX_VOLUME_ML: dict[str, float] = {"Sayaka": 458.0, "Kitahime": 324.0, "Corolle": 280.0}
# A synthetic tuber may exceed its cultivar's real maximum by at most this fraction.
MAX_VOLUME_MARGIN = 0.10

# The 2025 season (the public mesh-trait table's 230 tubers, all Kitahime): a much wider size range than 2023's
# Kitahime (a quarter under 50 ml, 7 % over 400 ml). Volume quantiles at QUANTILE_LEVELS, and the maximum.
SEASON_2025_VOLUME_ML: dict[str, tuple[float, ...]] = {"Kitahime": (20.0, 48.0, 153.0, 273.0, 424.0)}
SEASON_2025_MAX_VOLUME_ML: dict[str, float] = {"Kitahime": 588.0}
# The 2025 season's median aspect ratio (longest / shortest axis; 2023 Kitahime: 1.21), the one published
# 2025 shape statistic besides the volumes that does not depend on how the axis columns are ordered.
SEASON_2025_MEDIAN_ASPECT: dict[str, float] = {"Kitahime": 1.28}
