"""Tracking-error metrics of the path experiments (pure numpy; docs/experiments.md defines them).

In a plane (x-y, x-z, y-z) the 3-D positions are projected by dropping the third coordinate.
For an error vector (da, db) in that plane:

* mean Euclidean error  MEE = mean sqrt(da^2 + db^2)
* mean absolute error   MAE = mean (|da| + |db|)     (>= MEE, <= sqrt(2) MEE; 4/pi MEE for isotropic errors)

Two ways to pair a measured point with a desired one:

* **time-aligned**: the desired pose of the command the follower was executing (given);
* **path**: the nearest point of the densely sampled desired path, found in the plane itself
  (what one reads off a plot of both curves in that plane).
"""

from __future__ import annotations

import numpy as np

PLANES: dict[str, tuple[int, int]] = {"x-y": (0, 1), "x-z": (0, 2), "y-z": (1, 2)}


def _as_points(name: str, values) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name}: expected an (n, 3) array of positions, got shape {array.shape}")
    return array


def mee_mae(diff_2d: np.ndarray) -> dict[str, float | None]:
    """{mee_cm, mae_cm} of (n, 2) error vectors (None when empty)."""
    d = np.asarray(diff_2d, dtype=float).reshape(-1, 2)
    if d.shape[0] == 0:
        return {"mee_cm": None, "mae_cm": None}
    return {"mee_cm": float(np.mean(np.hypot(d[:, 0], d[:, 1]))), "mae_cm": float(np.mean(np.abs(d).sum(axis=1)))}


def time_aligned_errors(measured, desired) -> dict[str, dict]:
    """Per plane {mee_cm, mae_cm} of measured (n, 3) against desired (n, 3), paired row by row; plus ``3d``."""
    m, d = _as_points("measured", measured), _as_points("desired", desired)
    if m.shape != d.shape:
        raise ValueError(f"measured and desired differ in shape: {m.shape} vs {d.shape}")
    diff = m - d
    out = {plane: mee_mae(diff[:, list(axes)]) for plane, axes in PLANES.items()}
    out["3d"] = {"mee_cm": float(np.mean(np.linalg.norm(diff, axis=1))) if len(diff) else None}
    return out


def nearest_on_path(points_2d: np.ndarray, path_2d: np.ndarray) -> np.ndarray:
    """For each point (n, 2) the vector to the nearest vertex of the path (m, 2): (n, 2) point - nearest."""
    from scipy.spatial import cKDTree  # start-up: scipy (~0.5 s) only when a run is analyzed

    if len(path_2d) == 0:
        raise ValueError("the desired path is empty")
    _, index = cKDTree(path_2d).query(points_2d)
    return points_2d - path_2d[index]


def path_errors(measured, path) -> dict[str, dict]:
    """Per plane {mee_cm, mae_cm} of each measured point (n, 3) to the nearest point of ``path`` (m, 3) in that
    plane; plus ``3d`` (nearest in space). Sample the path densely (its spacing bounds the error from below)."""
    m, p = _as_points("measured", measured), _as_points("path", path)
    out = {}
    for plane, axes in PLANES.items():
        cols = list(axes)
        out[plane] = mee_mae(nearest_on_path(m[:, cols], p[:, cols]) if len(m) else np.zeros((0, 2)))
    if len(m):
        from scipy.spatial import cKDTree  # start-up: scipy (~0.5 s) only when a run is analyzed

        dist, _ = cKDTree(p).query(m)
        out["3d"] = {"mee_cm": float(np.mean(dist))}
    else:
        out["3d"] = {"mee_cm": None}
    return out


def approach_statistics(points) -> list[dict]:
    """Per approach point, over repeats: points (repeats, k, 3) -> [{mean_cm (3,), std_cm (3,)}].

    The standard deviation is the sample one (ddof = 1; 0 for a single repeat); NaN rows
    (a point not measured in a repeat) are left out.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points: expected (repeats, k, 3), got shape {p.shape}")
    stats = []
    for k in range(p.shape[1]):
        rows = p[:, k, :]
        rows = rows[~np.isnan(rows).any(axis=1)]
        if len(rows) == 0:
            stats.append({"mean_cm": None, "std_cm": None, "n": 0})
            continue
        std = rows.std(axis=0, ddof=1) if len(rows) > 1 else np.zeros(3)
        stats.append({"mean_cm": [float(v) for v in rows.mean(axis=0)], "std_cm": [float(v) for v in std],
                      "n": int(len(rows))})
    return stats


def mean_over_planes(errors: dict[str, dict], key: str = "mee_cm") -> float | None:
    values = [errors[p][key] for p in PLANES if errors.get(p, {}).get(key) is not None]
    return float(np.mean(values)) if values else None
