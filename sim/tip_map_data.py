"""The shipped default tip map (``sim/data/tip_map_default.npz``) and its generator.

Generating the default :class:`~sim.catheter.runtime.TipMap` (145 tip angles x 37 rolls of
rod statics with gravity) takes about 10 s, too long for every follower start, so the map is
shipped as package data and loaded in milliseconds. The file stores a *fingerprint* of
everything the map depends on (rod parameters, follower frame, grid, gravity); loading
checks it against the current model, so a changed model cannot silently use a stale map:
:func:`load_default_tip_map` then solves a fresh map (and says so on stderr).
``tests/follower_site/test_catheter_sim.py`` also compares the shipped table with freshly
solved rods at a few grid points.

A tracking marker on the tip (the paper's single 2 g Vicon marker) is a constant tip load
``m g`` downward; its map is a second shipped file, ``tip_map_marker_2g.npz``
(:data:`SHIPPED_MARKER_G`); other masses are solved at start-up.

Regenerate after changing the rod model or its defaults::

    python -m sim.tip_map_data            # writes sim/data/tip_map_default.npz and tip_map_marker_2g.npz
    python -m sim.tip_map_data --check    # exit 1 if a shipped file is stale
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from sim.catheter.kinematics import CatheterKinematics
from sim.catheter.runtime import DEFAULT_MAP_MAX_TIP_DEG, DEFAULT_MAP_ROLL_STEP_DEG, DEFAULT_MAP_TIP_STEP_DEG, TipMap

DEFAULT_MAP_FILE = "tip_map_default.npz"
SHIPPED_MARKER_G = (2.0,)  # marker masses with a shipped map (the paper's marker weighed 2 g)
MAP_FORMAT = 1  # bump when the meaning of the stored arrays changes


def map_file(marker_g: float = 0.0) -> str:
    return DEFAULT_MAP_FILE if marker_g == 0 else f"tip_map_marker_{marker_g:g}g.npz"


def marker_force_world_n(kinematics: CatheterKinematics, marker_g: float) -> tuple[float, float, float]:
    """The weight of a tip marker of ``marker_g`` grams as a world-frame force (N)."""
    up = np.asarray(kinematics.frame.up, dtype=float)
    force = -marker_g * 1e-3 * kinematics.frame.gravity_m_s2 * up / np.linalg.norm(up)
    return tuple(float(v) for v in force)


def fingerprint(kinematics: CatheterKinematics, max_tip_deg: float = DEFAULT_MAP_MAX_TIP_DEG,
                tip_step_deg: float = DEFAULT_MAP_TIP_STEP_DEG, roll_step_deg: float = DEFAULT_MAP_ROLL_STEP_DEG,
                gravity: bool = True, marker_g: float = 0.0) -> str:
    """Hex digest of what a tip map depends on (the knob model is applied at query time: not included)."""
    fields = (MAP_FORMAT, kinematics.params, kinematics.frame, float(max_tip_deg), float(tip_step_deg),
              float(roll_step_deg), bool(gravity))
    if marker_g:
        fields += (("marker_g", float(marker_g)),)
    return hashlib.sha256(repr(fields).encode()).hexdigest()[:16]


def generate_default(kinematics: CatheterKinematics | None = None, marker_g: float = 0.0) -> tuple[TipMap, str]:
    kin = kinematics or CatheterKinematics()
    return (TipMap.generate(kin, tip_force_world_n=marker_force_world_n(kin, marker_g)),
            fingerprint(kin, marker_g=marker_g))


def save_with_fingerprint(tip_map: TipMap, digest: str, path) -> None:
    """Like ``TipMap.save`` (``TipMap.load`` reads it), plus the fingerprint; compressed."""
    np.savez_compressed(path, tip_angles_deg=tip_map.tip_angles_deg, rolls_deg=tip_map.rolls_deg,
                        table=tip_map.table, fingerprint=np.array(digest))


def stored_fingerprint(path) -> str | None:
    with np.load(path) as data:
        return str(data["fingerprint"]) if "fingerprint" in data.files else None


def default_map_path(marker_g: float = 0.0) -> Path:
    return Path(str(resources.files("sim").joinpath("data", map_file(marker_g))))


def load_default_tip_map(kinematics: CatheterKinematics | None = None, path=None,
                         marker_g: float = 0.0) -> tuple[TipMap, dict]:
    """(map, info): the shipped map (for this marker mass) if its fingerprint matches the model, else a freshly
    solved one.

    ``info``: ``source`` (``shipped`` | ``file`` | ``generated``), ``path``, ``load_s``, ``marker_g``.
    ``path``: a map file of your own (``TipMap.save``/this module's format); it is used as is.
    """
    kin = kinematics or CatheterKinematics()
    start = time.perf_counter()

    def info(source, where):
        return {"source": source, "path": where, "load_s": round(time.perf_counter() - start, 4),
                "marker_g": marker_g}

    if path is not None:
        return TipMap.load(path, kin), info("file", str(path))
    shipped = default_map_path(marker_g)
    if shipped.is_file() and stored_fingerprint(shipped) == fingerprint(kin, marker_g=marker_g):
        return TipMap.load(shipped, kin), info("shipped", str(shipped))
    print(f"telecath: no shipped tip map matches the catheter model with a {marker_g:g} g marker ({shipped}); "
          "solving one (about 10 s; `python -m sim.tip_map_data` regenerates the shipped ones)", file=sys.stderr)
    tip_map, _ = generate_default(kin, marker_g)
    return tip_map, info("generated", None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.tip_map_data", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, metavar="DIR", help="folder to write to (default: the package's sim/data)")
    parser.add_argument("--check", action="store_true", help="only check the shipped file's fingerprint")
    args = parser.parse_args(argv)
    status = 0
    for marker_g in (0.0, *SHIPPED_MARKER_G):
        path = args.out / map_file(marker_g) if args.out else default_map_path(marker_g)
        if args.check:
            ok = path.is_file() and stored_fingerprint(path) == fingerprint(CatheterKinematics(), marker_g=marker_g)
            print(f"{path}: {'up to date' if ok else 'STALE or missing'}")
            status = status or (0 if ok else 1)
            continue
        start = time.perf_counter()
        tip_map, digest = generate_default(marker_g=marker_g)
        save_with_fingerprint(tip_map, digest, path)
        print(f"wrote {path} ({tip_map.table.shape[0]} x {tip_map.table.shape[1]} grid, marker {marker_g:g} g, "
              f"fingerprint {digest}) in {time.perf_counter() - start:.1f} s")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
