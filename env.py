"""Vectorized MuJoCo environment: N bipedal-wheeled robots on one stair-terrain height field.

Paper: ../shared/paper/dynawm.tex, §III-C (rewards, Table III), §IV-A (terrain, domain randomization, Table IV).

Every robot lives in its own simulation of a `mujoco.batch.Batch`; all simulations share one terrain
height field. State is read and written through `Batch.bind()` arrays, so observations, rewards, PD
control and resets are numpy over robots with no Python loop over robots.

    python env.py --bench [--num-envs N] [--seconds S]

benchmarks raw `Batch.step` against the full `env.step`.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import time

import mujoco
import numpy as np
import yaml
from mujoco import batch as mjbatch

ROOT = os.path.dirname(os.path.abspath(__file__))
ROBOT_XML = os.path.join(ROOT, "robot.xml")
DEFAULT_CONFIG = os.path.join(ROOT, "config.yaml")

JOINT_NAMES = ["abad_L", "hip_L", "knee_L", "wheel_L", "abad_R", "hip_R", "knee_R", "wheel_R"]
LEG = np.array([0, 1, 2, 4, 5, 6])    # position-controlled joints
WHEEL = np.array([3, 7])              # velocity-controlled joints
LEFT_LEG, RIGHT_LEG = np.array([0, 1, 2]), np.array([4, 5, 6])
HIP = np.array([1, 5])
KNEE = np.array([2, 6])
RISER_SAMPLE = 0.01                     # m between the terrain samples of riser_distance
SENSOR_NAMES = (["imu_gyro", "imu_acc", "imu_quat", "imu_vel"]
                + [f"{j}_pos" for j in JOINT_NAMES] + [f"{j}_vel" for j in JOINT_NAMES]
                + [f"{j}_tau" for j in JOINT_NAMES])
TERRAIN_TYPES = ("flat", "slope", "stairs_up", "stairs_down", "discrete", "rough")


# ----------------------------------------------------------------------------------------------
# Config: config.yaml holds the defaults; anything else may only override keys that exist there.
# ----------------------------------------------------------------------------------------------
class ConfigError(ValueError):
    """A config key that does not exist, a malformed override, or a range with low > high."""


# [low, high] ranges; a range with low > high is an error that names it.
RANGE_KEYS = tuple("env." + k for k in (
    "commands.lin_vel_x", "commands.ang_vel_z", "init.yaw", "terrain.step_height",
    "terrain.stairs.lane_lin_vel_x", "terrain.stairs.lane_heading",
    "terrain.discrete_block_size", "observation.height_scan.x", "observation.height_scan.y",
    *(f"randomization.{r}" for r in ("added_base_mass", "com_x", "com_y", "com_z", "friction", "restitution",
                                     "kp_factor", "kd_factor", "motor_strength", "init_joint_factor"))))


def _check_ranges(cfg: dict, prefix: str = "") -> None:
    """Raise ConfigError for any range of RANGE_KEYS (rooted at `prefix`) with low > high."""
    for key in RANGE_KEYS:
        if not key.startswith(prefix):
            continue
        node = cfg
        for part in key[len(prefix):].split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is None:
            continue
        if not (isinstance(node, list) and len(node) == 2):
            raise ConfigError(f"config range '{key}' must be [low, high], got {node!r}")
        if node[0] > node[1]:
            raise ConfigError(f"config range '{key}' has low > high: {node}")


# sections whose entries are names of the user's choosing: a config file may add a schedule or a profile
OPEN_SECTIONS = ("schedules.", "runner.profiles.")


def merge_config(base: dict, override: dict, prefix: str = "") -> dict:
    """Return base updated by override; every key of override must exist in base (but in OPEN_SECTIONS)."""
    out = copy.deepcopy(base)
    for k, v in (override or {}).items():
        key = f"{prefix}{k}"
        if k not in out and prefix in OPEN_SECTIONS:
            out[k] = copy.deepcopy(v)
            continue
        if k not in out:
            raise ConfigError(f"unknown config key '{key}'")
        if isinstance(out[k], dict):
            if not isinstance(v, dict):
                raise ConfigError(f"config key '{key}' is a section, got {v!r}")
            out[k] = merge_config(out[k], v, key + ".")
        else:
            out[k] = copy.deepcopy(v)
    return out


def apply_overrides(cfg: dict, overrides) -> dict:
    """Apply "a.b.c=value" strings (value parsed as YAML) to cfg; unknown keys raise ConfigError."""
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value")
        key, raw = item.split("=", 1)
        nested = yaml.safe_load(raw)
        for part in reversed(key.strip().split(".")):
            nested = {part: nested}
        cfg = merge_config(cfg, nested)
    return cfg


def load_config(path: str | None = DEFAULT_CONFIG, overrides=()) -> dict:
    """Defaults from the repository's config.yaml, merged with the YAML at `path`, then `overrides`."""
    with open(DEFAULT_CONFIG) as f:
        cfg = yaml.safe_load(f)
    if path and os.path.abspath(path) != DEFAULT_CONFIG:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"config file not found: {path}")
        with open(path) as f:
            cfg = merge_config(cfg, yaml.safe_load(f) or {})
    cfg = apply_overrides(cfg, overrides)
    _check_ranges(cfg)
    return cfg


# Keys added after checkpoints were first written, with the value that reproduces what the code did before the
# key existed; a checkpoint's config lacking one of these is filled in (upgrade_config), any other gap is an error.
# CURRENT: a parameter that the legacy value of another key leaves unused; it takes config.yaml's value.
CURRENT = "config.yaml's value"
LEGACY_VALUES = {
    "env.commands.heading_command": False,    # ω_z was drawn from ang_vel_z directly
    "env.commands.heading": CURRENT,          # unused when heading_command is false
    "env.commands.heading_gain": CURRENT,
    "env.terrain.stairs.geometry": "boxes",   # evaluation lanes were always boxes
    "env.terrain.stairs_geometry": "heightfield",   # training stairs tiles were height-field ramps
    "env.rewards.scales.stairs_air_time": 0.0,   # no stepping aid
    "env.rewards.scales.stairs_clearance": 0.0,
    "env.rewards.scales.stairs_hop_ref": 0.0,   # no reference hop
    "env.rewards.hop_ref_zones": CURRENT,     # unused when the aid weighs 0
    "env.rewards.hop_ref_knee": CURRENT,
    "env.rewards.hop_ref_sigma": CURRENT,
    "env.rewards.hop_ref_lookahead": CURRENT,
    "env.rewards.hop_ref_min_rise": CURRENT,
    "env.rewards.air_time_min": CURRENT,      # unused when the aids weigh 0
    "env.rewards.air_time_max": CURRENT,
    "env.rewards.clearance_max": CURRENT,
    "env.rewards.stepping_aids_where": "stairs_up",   # the aids paid on stairs-up tiles only
    "env.termination.stall_time_s": 0.0,      # no stall termination
    "env.rewards.scales.stall": 0.0,
    "env.termination.stall_distance": CURRENT,
    "runner.max_wall_min": None,              # no wall-time limit
    "algorithm.hop_bc_coef": 0.0,             # no reference-hop imitation
    "algorithm.lr_hop_bc": CURRENT,           # unused when hop_bc_coef is 0
    "env.rewards.hop_ref_lean": [0.0, 0.0, 0.0],   # hips at -knee / 2 in every zone
    "env.rewards.scales.stairs_climb": 0.0,   # no climb-progress aid
    "algorithm.hop_bc_anchor": 0.0,           # imitation without the anchor
    "algorithm.hop_bc_actor_only": False,     # imitation trained θᵗ and θ
    "algorithm.hop_mix": 0.0,                 # no reference-hop action mix
    "algorithm.hop_mix_iterations": CURRENT,  # unused when hop_mix is 0
    "env.terrain.stairs.flat_field_columns": 0,   # no flat field beside the lanes
    "env.terrain.stairs.flat_field_size": CURRENT,
    "env.terrain.stairs.lane_lin_vel_x": None,    # the lanes drove env.commands
    "env.terrain.stairs.lane_heading": None,
    "runner.schedule": None,                  # one stage to runner.iterations
    "schedules": CURRENT,
}


def hop_reference(d: np.ndarray, zones, knee) -> np.ndarray:
    """Knee reference (rad) of the reference hop (rewards.hop_ref_*) at riser distances `d` (m, any shape):
    knee[0] (crouch) for zones[0] >= d > zones[1], knee[1] (extension) for zones[1] >= d > zones[2], knee[2]
    (tuck) for d <= zones[2]; NaN outside the zones (no riser ahead, or too far). Any per-zone triple works
    as `knee` (hop_ref_actions passes the hip leans too)."""
    d0, d1, d2 = zones
    return np.select([(d <= d0) & (d > d1), (d <= d1) & (d > d2), d <= d2], [float(k) for k in knee], np.nan)


def upgrade_config(cfg: dict) -> tuple:
    """(config with LEGACY_VALUES filled in where missing, the dotted keys filled); ConfigError for any other
    key of config.yaml that the config lacks (a config from an incompatible version)."""
    cfg = copy.deepcopy(cfg)
    reference = load_config(None)
    filled = []
    for key, value in LEGACY_VALUES.items():
        *path, leaf = key.split(".")
        node, ref = cfg, reference
        for part in path:
            node = node.get(part) if isinstance(node, dict) else None
            ref = ref[part]
        if isinstance(node, dict) and leaf not in node:
            node[leaf] = copy.deepcopy(ref[leaf] if value is CURRENT else value)
            filled.append(key)

    def missing(ref, have, prefix):
        for k, v in ref.items():
            if k not in have:
                yield prefix + k
            elif isinstance(v, dict) and isinstance(have[k], dict) and k != "profiles":
                yield from missing(v, have[k], f"{prefix}{k}.")
    gaps = list(missing(reference, cfg, ""))
    if gaps:
        raise ConfigError(f"config lacks keys {gaps}: written by an incompatible version of this code")
    return cfg, filled


def default_env_config() -> dict:
    """The `env` section of the repository's config.yaml."""
    return load_config(None)["env"]


def flat_world(cfg: dict) -> dict:
    """The terrain config, with flat mode's border widened so that no robot drives off the ground in one episode.

    Flat mode is one tile with `border` around it. A robot told to drive straight covers up to
    max|v_x| * episode_length_s (16 m for Table IV's 0.8 m/s over 20 s), and at the map's edge it falls
    into the void: with the 5 m border, robots with a forward-only command (the stairs recipe's
    0.3-0.6 m/s, heading 0) left the 9 m half-map after 16-20 s and were counted as falls (README
    "Choices"). 1.5x the command covers a robot that overshoots it. The other modes keep their border.
    """
    t = cfg["terrain"]
    if t["mode"] != "flat":
        return t
    reach = 1.5 * max(abs(v) for v in cfg["commands"]["lin_vel_x"]) * cfg["episode_length_s"] + cfg["init"]["xy_offset"]
    return {**t, "border": max(t["border"], float(np.ceil(reach - t["tile_size"] / 2)))}   # whole m: exact at 0.5 m spacing


# ----------------------------------------------------------------------------------------------
# Terrain: one height field, a grid of tiles (rows = difficulty levels, columns = types).
# ----------------------------------------------------------------------------------------------
class Terrain:
    """Height samples `heights[ix, iy]` at x = x0 + ix*hs, y = y0 + iy*hs (metres).

    Per tile (level, type): `origins` (spawn point, x y z) and `labels` (step height, 0 off stairs);
    `types` names the columns (terrain types, or the lanes in stairs mode).
    """

    def __init__(self, cfg: dict, rng: np.random.Generator):
        self.mode = cfg["mode"]
        self._min4 = None
        self.boxes = []                # (centre xyz, half sizes xyz) of solid boxes MuJoCo collides with
        self.collision_heights = None  # the height field MuJoCo collides with, where it differs from `heights`
        if self.mode == "stairs":
            self._build_stairs(cfg["stairs"], rng)
        elif self.mode in ("curriculum", "flat"):
            self._build_grid(cfg, rng)
        else:
            raise ConfigError(f"env.terrain.mode must be curriculum, flat or stairs, got '{self.mode}'")

    # -- grid of training tiles ----------------------------------------------------------------
    def _build_grid(self, cfg, rng):
        # a flat surface is exact at any spacing, and a coarse one has fewer prisms for the wheels to
        # test against: flat mode steps 2.5x faster at 0.5 m than at 0.05 m
        hs = self.hs = cfg["horizontal_scale"] if self.mode == "curriculum" else 0.5
        types = ["flat"] if self.mode == "flat" else list(cfg["types"])
        for t in types:
            if t not in TERRAIN_TYPES:
                raise ConfigError(f"env.terrain.types: unknown terrain type '{t}' (one of {TERRAIN_TYPES})")
        self.types = types
        levels = 1 if self.mode == "flat" else cfg["num_levels"]
        n = int(round(cfg["tile_size"] / hs))          # samples per tile side
        nb = int(round(cfg["border"] / hs))
        self.heights = np.zeros((levels * n + 2 * nb + 1, len(types) * n + 2 * nb + 1), np.float32)
        self.x0 = self.y0 = -nb * hs
        self.origins = np.zeros((levels, len(types), 3))
        self.labels = np.zeros((levels, len(types)))
        self.geometry = cfg["stairs_geometry"]
        if self.geometry not in ("boxes", "heightfield"):
            raise ConfigError(f"env.terrain.stairs_geometry must be boxes or heightfield, got '{self.geometry}'")
        for lv in range(levels):
            d = lv / max(levels - 1, 1)                # difficulty in [0, 1]
            for c, t in enumerate(types):
                tile, label = self._tile(t, d, n, cfg, rng)
                ix, iy = nb + lv * n, nb + c * n
                self.heights[ix:ix + n, iy:iy + n] = tile
                self.origins[lv, c] = ((lv + 0.5) * n * hs, (c + 0.5) * n * hs, tile[n // 2, n // 2])
                self.labels[lv, c] = label
                if self.geometry == "boxes" and t in ("stairs_up", "stairs_down"):
                    if self.collision_heights is None:
                        self.collision_heights = self.heights.copy()
                    self.collision_heights[ix:ix + n, iy:iy + n] = self._add_step_boxes(tile, ix, iy)

    def _add_step_boxes(self, tile, ix, iy):
        """Stairs tile as solid boxes (vertical risers, exact at any spacing); returns the tile's collision heights.

        A height field joins neighbouring samples by a ramp, so at 0.1 m spacing a 12 cm riser is a 50 deg
        incline that a wheel rolls up whenever friction > tan(50 deg), where real stairs need the wheel lifted.
        Every ring of equal height (one step's tread, a square annulus; or the pyramid's top square) becomes
        four boxes (or one) from under the lowest tread up to the tread. The rings do not overlap, so a wheel
        is tested against the one or two boxes under it. Under them the collision height field is flat at
        the lowest tread, except the outer ring, kept at its height so the tile meets its neighbours.
        """
        hs, n = self.hs, tile.shape[0]
        x = self.x0 + (ix + np.arange(n)) * hs       # sample coordinates
        y = self.y0 + (iy + np.arange(n)) * hs
        lo = float(tile.min())
        bottom = lo - 0.1                            # m, boxes reach this far under the lowest tread
        for v in np.unique(tile):
            if v <= lo:
                continue
            ring = tile == v
            ii, jj = np.flatnonzero(ring.any(1)), np.flatnonzero(ring.any(0))
            xa, xb, ya, yb = x[ii[0]] - hs / 2, x[ii[-1]] + hs / 2, y[jj[0]] - hs / 2, y[jj[-1]] + hs / 2
            hole = ~ring[ii[0]:ii[-1] + 1, jj[0]:jj[-1] + 1]    # the inner rings, a centred square
            if hole.any():
                hi_, hj = np.flatnonzero(hole.any(1)) + ii[0], np.flatnonzero(hole.any(0)) + jj[0]
                ha, hb, ka, kb = x[hi_[0]] - hs / 2, x[hi_[-1]] + hs / 2, y[hj[0]] - hs / 2, y[hj[-1]] + hs / 2
                parts = ((xa, xb, ya, ka), (xa, xb, kb, yb), (xa, ha, ka, kb), (hb, xb, ka, kb))
            else:
                parts = ((xa, xb, ya, yb),)
            for x0, x1, y0, y1 in parts:
                self.boxes.append((((x0 + x1) / 2, (y0 + y1) / 2, (v + bottom) / 2),
                                   ((x1 - x0) / 2, (y1 - y0) / 2, (v - bottom) / 2)))
        edge = tile[0, 0]
        return np.where(tile == edge, edge, lo)

    def _tile(self, kind, d, n, cfg, rng):
        """Heights of one n x n tile of difficulty d, and its label (step height, 0 off stairs)."""
        hs = self.hs
        c = (np.arange(n) - (n - 1) / 2) * hs
        ring = np.maximum(np.abs(c)[:, None], np.abs(c)[None, :])   # Chebyshev distance to the centre
        half_platform = cfg["platform_size"] / 2
        if kind == "flat":
            return np.zeros((n, n)), 0.0
        if kind == "slope":   # pyramid with a flat top: going out from the centre descends
            slope = np.tan(np.radians(cfg["max_slope_deg"] * d))
            return slope * (ring.max() - np.maximum(ring, half_platform)), 0.0
        if kind in ("stairs_up", "stairs_down"):
            lo, hi = cfg["step_height"]
            step = lo + (hi - lo) * d
            # rings counted from the tile edge (height 0 there, as the neighbours); the centre platform
            # is the innermost ring. stairs_up: a pit, climbed on the way out; stairs_down: a pyramid.
            tread = cfg["step_tread"]
            k = np.floor((ring.max() + hs / 2 - ring) / tread)
            k_max = np.floor((ring.max() + hs / 2 - half_platform) / tread)
            k = np.minimum(k, k_max)
            return (step if kind == "stairs_down" else -step) * k, step
        if kind == "discrete":   # random rectangular blocks of height +-h or +-h/2
            h = cfg["max_discrete_height"] * max(d, 0.1)
            tile = np.zeros((n, n))
            lo, hi = cfg["discrete_block_size"]
            for _ in range(cfg["discrete_num_blocks"]):
                w, l = (rng.uniform(lo, hi, 2) / hs).astype(int)
                i, j = rng.integers(0, n - w), rng.integers(0, n - l)
                tile[i:i + w, j:j + l] = rng.choice([-h, -h / 2, h / 2, h])
            tile[ring < half_platform] = 0.0      # keep the spawn platform flat
            return tile, 0.0
        if kind == "rough":
            r = cfg["max_rough"] * max(d, 0.1)
            return rng.uniform(-r, r, (n, n)), 0.0
        raise AssertionError(kind)

    # -- evaluation staircases -----------------------------------------------------------------
    def _build_stairs(self, cfg, rng):
        """Lanes along y, each: flat run-up, num_steps ascending steps, flat top landing (facing +x)."""
        lanes = cfg["lanes"]
        if not lanes:
            raise ConfigError("env.terrain.stairs.lanes is empty")
        keys = {"tread", "riser", "num_steps", "riser_noise", "tread_noise", "lip"}
        for i, lane in enumerate(lanes):
            if set(lane) != keys:
                bad = sorted(set(lane) ^ keys)
                raise ConfigError(f"env.terrain.stairs.lanes[{i}]: unknown or missing keys {bad}")
        hs = self.hs = cfg["horizontal_scale"]
        self.geometry = cfg["geometry"]
        if self.geometry not in ("boxes", "heightfield"):
            raise ConfigError(f"env.terrain.stairs.geometry must be boxes or heightfield, got '{self.geometry}'")
        n_field = int(cfg["flat_field_columns"])
        if n_field < 0:
            raise ConfigError(f"env.terrain.stairs.flat_field_columns must be >= 0, got {n_field}")
        field = float(cfg["flat_field_size"]) if n_field else 0.0
        profiles = []
        for lane in lanes:
            x = cfg["run_up"]
            edges, tops = [x], [0.0]
            for _ in range(lane["num_steps"]):
                tops.append(tops[-1] + lane["riser"] + rng.uniform(-1, 1) * lane["riser_noise"])
                x += lane["tread"] + rng.uniform(-1, 1) * lane["tread_noise"]
                edges.append(x)
            profiles.append((np.array(edges[:-1]), np.array(tops[1:]), edges[-1], lane))
        length = max(max(p[2] for p in profiles) + cfg["landing"], field)
        lane_w = cfg["lane_width"]
        nb = int(round(cfg["border"] / hs))
        nx = int(round(length / hs)) + 2 * nb + 1
        ny = int(round((lane_w * len(lanes) + field) / hs)) + 2 * nb + 1
        self.x0 = self.y0 = -nb * hs
        xs = self.x0 + np.arange(nx) * hs
        self.heights = np.zeros((nx, ny), np.float32)
        self.num_lanes, n_cols = len(lanes), len(lanes) + n_field
        self.lane_start_x = np.full(n_cols, np.nan)       # NaN on the flat field's columns: no flight there
        self.lane_top_x = np.full(n_cols, np.nan)
        self.lane_end_x = np.full(n_cols, length)
        self.lane_y = (np.arange(len(lanes)) + 0.5) * lane_w
        self.origins = np.zeros((1, n_cols, 3))
        self.labels = np.zeros((1, n_cols))
        # the flat field (not in the paper): a square beside the last lane; its columns spawn at its centre
        self.origins[0, len(lanes):] = (field / 2, lane_w * len(lanes) + field / 2, 0.0)
        boxes = []          # the solid steps and lips (collided with when geometry is boxes)
        for i, (edges, tops, top_x, lane) in enumerate(profiles):
            y_half = lane_w / 2
            for k, (x0, top) in enumerate(zip(edges, tops)):
                x1 = edges[k + 1] if k + 1 < len(edges) else length
                # solid from 0.1 m under the ground up to the tread
                boxes.append((((x0 + x1) / 2, self.lane_y[i], (top - 0.1) / 2),
                              ((x1 - x0) / 2, y_half, (top + 0.1) / 2)))
                if lane["lip"] > 0:   # one height-map sample wide, as in the height map
                    boxes.append(((x0 + hs / 2, self.lane_y[i], top + lane["lip"] / 2),
                                  (hs / 2, y_half, lane["lip"] / 2)))
            # a step's rise sits at its edge: samples at x >= edge take that step's height
            idx = np.searchsorted(edges, xs + 1e-9, side="right") - 1
            prof = np.where(idx >= 0, tops[np.clip(idx, 0, None)], 0.0)
            # a raised lip, one sample wide, on the nosing of every step (irregular stairs, §IV-D)
            prof[np.searchsorted(xs, edges - 1e-9)] += lane["lip"]
            j0 = nb + int(round(i * lane_w / hs))
            self.heights[:, j0:j0 + int(round(lane_w / hs)) + 1] = prof[:, None]
            self.lane_start_x[i], self.lane_top_x[i] = edges[0], top_x
            self.origins[0, i] = (cfg["start_x"], self.lane_y[i], 0.0)
            self.labels[0, i] = lane["riser"]
        self.types = [f"lane{i}" for i in range(len(lanes))] + ["flat_field"] * n_field
        if self.geometry == "boxes":
            self.boxes = boxes

    # -- queries -------------------------------------------------------------------------------
    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain height under points (any shape), the minimum of the 2 x 2 surrounding samples."""
        if self._min4 is None:   # min over each 2 x 2 block, once: one gather per query point
            h = self.heights
            self._min4 = np.minimum(np.minimum(h[:-1, :-1], h[1:, :-1]), np.minimum(h[:-1, 1:], h[1:, 1:]))
        nx, ny = self._min4.shape
        i = np.clip(((x - self.x0) / self.hs).astype(np.int64), 0, nx - 1)
        j = np.clip(((y - self.y0) / self.hs).astype(np.int64), 0, ny - 1)
        return self._min4.ravel()[i * ny + j]

    def add_to_spec(self, spec: mujoco.MjSpec):
        """Add the terrain to a robot spec: the height field (or, for box stairs lanes, a ground plane) and
        the boxes (stairs lanes and, with stairs_geometry: boxes, the training grid's stairs tiles).

        Steps are boxes: their edges are exact at any tread, and a wheel's collision with a box is
        analytic, where the height field tests every prism under the wheel (at the 1-2 cm spacing exact
        treads need, 3-6x the cost of a whole physics step at 5 cm).
        """
        if self.mode == "stairs" and self.geometry == "boxes":
            self._add_geom(spec, "ground", mujoco.mjtGeom.mjGEOM_PLANE, [0, 0, 0], [0, 0, 1])
        else:
            h = self.heights if self.collision_heights is None else self.collision_heights
            nx, ny = h.shape
            lo, hi = float(h.min()), float(h.max())
            elev = max(hi - lo, 1e-3)
            hf = spec.add_hfield()
            hf.name = "terrain"
            hf.nrow, hf.ncol = ny, nx            # MuJoCo: rows run along y, columns along x
            hf.size = [(nx - 1) * self.hs / 2, (ny - 1) * self.hs / 2, elev, 1.0]
            hf.userdata = ((h.T - lo) / elev).ravel().astype(np.float32).tolist()
            g = self._add_geom(spec, "terrain", mujoco.mjtGeom.mjGEOM_HFIELD,
                               [self.x0 + (nx - 1) * self.hs / 2, self.y0 + (ny - 1) * self.hs / 2, lo], [0, 0, 0])
            g.hfieldname = "terrain"
        for k, (pos, half) in enumerate(self.boxes):
            self._add_geom(spec, f"step{k}", mujoco.mjtGeom.mjGEOM_BOX, pos, half)

    @staticmethod
    def _add_geom(spec, name, kind, pos, size):
        g = spec.worldbody.add_geom()
        g.name, g.type, g.pos, g.size = name, kind, list(pos), list(size)
        g.contype, g.conaffinity = 0, 1
        # friction and restitution come from the robot's geoms: friction combines by max (the terrain's
        # is the lowest randomized value) and solref by solmix weight (the terrain's weight is ~0).
        g.friction = [0.1, 0.005, 0.0001]
        g.solmix = 1e-6
        g.rgba = [0.55, 0.6, 0.65, 1]
        return g


# ----------------------------------------------------------------------------------------------
# Small math helpers, vectorized over robots.
# ----------------------------------------------------------------------------------------------
def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate world vectors v (N, 3) into the frames of quaternions q (N, 4), w first."""
    w, u = q[:, :1], q[:, 1:]
    return v * (2 * w * w - 1) - np.cross(u, v) * 2 * w + u * 2 * np.sum(u * v, axis=1, keepdims=True)


def yaw_of(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def restitution_to_dampratio(e: np.ndarray) -> np.ndarray:
    """Damping ratio of MuJoCo's contact spring-damper for a robot restitution e (Table IV).

    MuJoCo has no restitution parameter. The paper trained in IsaacGym, whose default combines the two
    surfaces' restitutions by their average; with a terrain of restitution 0 the contact rebounds with
    e/2. A mass-spring-damper of damping ratio z rebounds with exp(-z pi / sqrt(1 - z^2)), so
    z = -ln(e/2) / sqrt(pi^2 + ln^2(e/2)); e = 0 gives a critically damped contact (z = 1).
    """
    le = np.log(np.clip(np.asarray(e) / 2, 1e-12, 0.5))
    return np.minimum(-le / np.sqrt(np.pi ** 2 + le ** 2), 1.0)


# ----------------------------------------------------------------------------------------------
# The environment.
# ----------------------------------------------------------------------------------------------
class WheelLeggedEnv:
    """N robots, each in its own simulation of one Batch, on one shared terrain.

    Observation layout (pieces in order, sizes in `obs_layout` / `privileged_layout`):
      o_t (proprioceptive, actor and student):
        ang_vel 3 (base frame, x0.25) | projected_gravity 3 | commands 2 (v_x x2, omega_z x0.25) |
        leg_joint_pos 6 (q - q_def) | joint_vel 8 (x0.05) | last_actions 8       -> 30
      s_t (privileged, teacher and critic) = clean o_t, then
        base_lin_vel 3 (base frame, x2) | base_height 1 (m above the terrain under the base) |
        height_scan nx*ny (clip(base_z - h - nominal_height, -1, 1), yaw-aligned grid) |
        wheel_contact_forces 6 (world frame, x0.01 per N) |
        dynamics_params 9 (friction, restitution, added mass kg, CoM offset xyz m, motor strength,
        kp factor, kd factor)
    The student's input is the history of o_t, `obs_history` (N, H, 30), oldest first.
    """

    def __init__(self, cfg_env: dict, num_envs: int, seed: int = 0):
        self.cfg = cfg = merge_config(default_env_config(), cfg_env, "env.")
        _check_ranges(cfg, "env.")
        self.num_envs = N = int(num_envs)
        if N < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        self.rng = np.random.default_rng(seed)
        sim, ctl = cfg["sim"], cfg["control"]
        self.sim_dt, self.decimation = sim["dt"], sim["decimation"]
        self.dt = self.sim_dt * self.decimation
        self.max_episode_length = int(np.ceil(cfg["episode_length_s"] / self.dt))
        self.history_len = cfg["observation"]["history_len"]

        # -- model: robot.xml + the terrain height field -----------------------------------------
        self.terrain = Terrain(flat_world(cfg), self.rng)
        spec = mujoco.MjSpec.from_file(ROBOT_XML)
        if sim["wheel_shape"] == "sphere":
            for side in "LR":
                g = spec.geom(f"wheel_{side}")
                g.type = mujoco.mjtGeom.mjGEOM_SPHERE
                g.size = [g.size[0], 0, 0]
        elif sim["wheel_shape"] != "cylinder":
            raise ConfigError(f"env.sim.wheel_shape must be cylinder or sphere, got '{sim['wheel_shape']}'")
        self.terrain.add_to_spec(spec)
        self.model = m = spec.compile()
        m.opt.timestep = self.sim_dt

        # ids looked up by name once
        self.joint_qpos = np.array([m.joint(j).qposadr[0] for j in JOINT_NAMES])
        self.joint_dof = np.array([m.joint(j).dofadr[0] for j in JOINT_NAMES])
        assert [m.actuator(i).name for i in range(m.nu)] == JOINT_NAMES
        self.base_body = m.body("base").id
        self.wheel_bodies = np.array([m.body("wheel_L").id, m.body("wheel_R").id])
        self.wheel_radius = float(m.geom("wheel_L").size[0])     # m
        self.contact_bodies = np.array([m.body(b).id for b in cfg["termination"]["contact_bodies"]])
        self.robot_geoms = np.array([i for i in range(m.ngeom) if m.geom_bodyid[i] != 0])
        key = m.keyframe("home")
        self.qpos_home = key.qpos.copy()
        self.nominal_height = float(key.qpos[2])
        self.base_mass0 = float(m.body_mass[self.base_body])

        self.default_joint_pos = np.array(ctl["default_joint_pos"], dtype=np.float64)
        if self.default_joint_pos.shape != (8,):
            raise ConfigError("env.control.default_joint_pos must have 8 values")
        self.torque_limit = np.where(np.isin(np.arange(8), WHEEL), ctl["torque_limit_wheel"], ctl["torque_limit_leg"])
        self.kp0 = np.where(np.isin(np.arange(8), WHEEL), 0.0, ctl["kp_leg"])
        self.kd0 = np.where(np.isin(np.arange(8), WHEEL), ctl["kd_wheel"], ctl["kd_leg"])

        # -- the batch and its live arrays -------------------------------------------------------
        self.batch = mjbatch.Batch(m, nsim=N, nthread=sim["nthread"])
        b = self.batch
        self._qpos, self._qvel, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self._time = b.bind("time")
        self._cfrc = b.bind("cfrc_ext")      # contact wrenches, from the start of the last substep
        self._xpos = b.bind("xpos")
        self._body_mass = b.expand("body_mass")
        self._body_ipos = b.expand("body_ipos")
        self._geom_friction = b.expand("geom_friction")
        self._geom_solref = b.expand("geom_solref")
        self.body_ipos0 = m.body_ipos[self.base_body].copy()

        # -- observation layout ------------------------------------------------------------------
        scan = cfg["observation"]["height_scan"]
        gx = np.linspace(*scan["x"], scan["nx"])
        gy = np.linspace(*scan["y"], scan["ny"])
        self.scan_points = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        self._scan_x, self._scan_y = self.scan_points.T.astype(np.float32)
        self.obs_layout = [("ang_vel", 3), ("projected_gravity", 3), ("commands", 2),
                           ("leg_joint_pos", 6), ("joint_vel", 8), ("last_actions", 8)]
        self.privileged_layout = [("proprio", self._size(self.obs_layout)), ("base_lin_vel", 3),
                                  ("base_height", 1), ("height_scan", len(self.scan_points)),
                                  ("wheel_contact_forces", 6), ("dynamics_params", 9)]
        self.num_obs = self._size(self.obs_layout)
        self.num_privileged = self._size(self.privileged_layout)
        self.num_actions = 8
        self._noise_vec = self._build_noise_vector()

        # -- rewards (Table III): term name -> weight; functions are `_reward_<name>` -----------------
        self.reward_scales = dict(cfg["rewards"]["scales"])
        for name in self.reward_scales:
            if not hasattr(self, f"_reward_{name}"):
                raise ConfigError(f"env.rewards.scales: no reward term '{name}'")
        # a term weighted 0 is neither computed nor logged (legged_gym), so an unused aid costs nothing
        self.reward_terms = [n for n, w in self.reward_scales.items() if w != 0.0]
        self._climb_on = "stairs_climb" in self.reward_terms     # keep the climb_best ratchet only then

        # -- per-robot state ---------------------------------------------------------------------
        self.commands = np.zeros((N, 2))            # v_x (m/s), omega_z (rad/s)
        self.actions = np.zeros((N, 8))
        self.last_actions = np.zeros((N, 8))
        self.last_last_actions = np.zeros((N, 8))
        self.last_joint_vel = np.zeros((N, 8))
        self.last_base_vel_w = np.zeros((N, 3))
        self.torques = np.zeros((N, 8))
        self.episode_step = np.zeros(N, np.int64)
        self.command_timer = np.zeros(N)
        self.heading_cmd = np.zeros(N)   # rad, world-frame target heading (commands.heading_command)
        self.episode_sums = np.zeros((N, len(self.reward_terms)))
        self.commanded_distance = np.zeros(N)
        self.obs_history = np.zeros((N, self.history_len, self.num_obs), np.float32)
        # randomized parameters (Table IV); factors are 1 and offsets 0 with randomization off
        self.friction = np.ones(N)
        self.restitution = np.zeros(N)
        self.added_mass = np.zeros(N)
        self.com_offset = np.zeros((N, 3))
        self.motor_strength = np.ones(N)
        self.kp_factor = np.ones(N)
        self.kd_factor = np.ones(N)
        # curriculum: a robot keeps its column (type / lane) and moves between rows (levels)
        n_levels, n_types = self.terrain.origins.shape[:2]
        self.terrain_type = np.arange(N) % n_types
        # robots whose column is a stairs-up tile: where the stepping aids (stairs_air_time, stairs_clearance) pay
        # (in stairs mode every lane climbs, so the aids pay everywhere: a stairs-practice stage, README);
        # rewards.stepping_aids_where: everywhere pays them on every tile (a stepping stage, README)
        stairs_up_cols = [c for c, t in enumerate(self.terrain.types) if t == "stairs_up"]
        # stairs mode: robots on a stair lane (not on the flat field beside them, terrain.stairs.flat_field_columns)
        self.on_lane = (self.terrain_type < self.terrain.num_lanes) if self.terrain.mode == "stairs" \
            else np.zeros(N, bool)
        self.on_stairs_up = np.isin(self.terrain_type, stairs_up_cols) | self.on_lane
        where = cfg["rewards"]["stepping_aids_where"]
        if where not in ("stairs_up", "everywhere"):
            raise ConfigError(f"env.rewards.stepping_aids_where must be stairs_up or everywhere, got '{where}'")
        self.aid_tiles = self.on_stairs_up | (where == "everywhere")
        init_max = min(cfg["terrain"]["init_max_level"], n_levels - 1) if self.terrain.mode == "curriculum" else 0
        self.terrain_level = self.rng.integers(0, init_max + 1, N)
        self.env_origins = np.zeros((N, 3))
        self._expected_time = np.zeros(N)
        self._down = np.tile([0.0, 0.0, -1.0], (N, 1))
        # derived state, refreshed in place by _refresh_state
        self.base_pos, self.base_lin_vel, self.base_ang_vel = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((N, 3))
        self.base_quat, self.projected_gravity, self.base_lin_acc = np.zeros((N, 4)), np.zeros((N, 3)), np.zeros((N, 3))
        self.joint_pos, self.joint_vel = np.zeros((N, 8)), np.zeros((N, 8))
        self.wheel_forces, self.wheel_pos_b = np.zeros((N, 2, 3)), np.zeros((N, 2, 3))
        self.wheel_contact = np.zeros((N, 2), bool)
        self.wheel_pos_w = np.zeros((N, 2, 3))      # m, wheel centres in the world frame
        self.wheel_air_time = np.zeros((N, 2))      # s each wheel has been off the ground, 0 in contact
        self.climb_best = np.zeros(N)               # m, highest ground under both wheels this episode (stairs_climb)
        self.stall_anchor = np.zeros((N, 2))        # m, base xy where the robot last moved stall_distance
        self.stall_timer = np.zeros(N)              # s since then
        self.touchdown_air_time = np.zeros((N, 2))  # s of flight that ended at this step (0 if none)
        self.terrain_label = np.zeros(N)

    @staticmethod
    def _size(layout):
        return sum(s for _, s in layout)

    def _build_noise_vector(self):
        """Uniform noise half-widths for each entry of o_t, in observation units."""
        nz, sc = self.cfg["observation"]["noise"], self.cfg["observation"]["scales"]
        per_piece = {"ang_vel": nz["ang_vel"] * sc["ang_vel"], "projected_gravity": nz["gravity"],
                     "commands": 0.0, "leg_joint_pos": nz["joint_pos"],
                     "joint_vel": nz["joint_vel"] * sc["joint_vel"], "last_actions": 0.0}
        return np.concatenate([np.full(s, per_piece[n]) for n, s in self.obs_layout]) * nz["level"]

    # ------------------------------------------------------------------------------------------
    # Public API
    # ------------------------------------------------------------------------------------------
    def reset(self) -> dict:
        """Reset every robot; return the observation dict."""
        self._reset_robots(np.arange(self.num_envs))
        self._refresh_state()
        if self._climb_on:
            self.climb_best[:] = self._ground_under_wheels()
        self._update_heading_command()
        return self._observe(np.arange(self.num_envs), self._height_scan())

    def step(self, actions: np.ndarray):
        """Apply actions (N, 8) for one policy step (decimation physics steps).

        Returns (obs, reward, done, info), described in README.md ("The environment", API).
        """
        cfg = self.cfg
        clip = cfg["control"]["clip_actions"]
        self.actions = np.clip(np.asarray(actions, dtype=np.float64), -clip, clip)
        ctl = cfg["control"]
        q_target = self.default_joint_pos + ctl["leg_action_scale"] * self.actions
        qd_target = np.zeros_like(self.actions)
        qd_target[:, WHEEL] = ctl["wheel_action_scale"] * self.actions[:, WHEEL]
        kp = self.kp0 * self.kp_factor[:, None]
        kd = self.kd0 * self.kd_factor[:, None]

        unstable = np.zeros(self.num_envs, bool)
        for _ in range(self.decimation):
            q = self._qpos[:, self.joint_qpos]
            qd = self._qvel[:, self.joint_dof]
            # PD every physics step: legs track positions, wheels velocities (kp is 0 on the wheels)
            tau = kp * (q_target - q) + kd * (qd_target - qd)
            self.torques = np.clip(tau, -self.torque_limit, self.torque_limit) * self.motor_strength[:, None]
            self._ctrl[:] = self.torques
            unstable |= self._physics_step(unstable)
        self._expected_time += self.decimation * self.sim_dt

        self._refresh_state()
        # MuJoCo may reset an unstable simulation by itself (time back to 0, robot at qpos0): catch it
        unstable |= np.abs(self._time - self._expected_time) > 1e-6
        unstable |= ~np.isfinite(self._qvel).all(1) | (np.abs(self._qvel).max(1) > cfg["termination"]["max_qvel"])
        unstable |= ~np.isfinite(self._qpos).all(1)

        self.episode_step += 1
        self.command_timer += self.dt
        self.commanded_distance += np.abs(self.commands[:, 0]) * self.dt
        self.touchdown_air_time = np.where(self.wheel_contact, self.wheel_air_time, 0.0)
        self.wheel_air_time = np.where(self.wheel_contact, 0.0, self.wheel_air_time + self.dt)
        self._update_stall_timer()

        # rewards: each term times its weight and dt (reward per policy step = weighted rate x dt)
        terms = np.stack([getattr(self, f"_reward_{n}")() for n in self.reward_terms], 1)
        terms = np.nan_to_num(terms) * np.array([self.reward_scales[n] for n in self.reward_terms]) * self.dt
        terms[unstable] = 0.0
        reward = terms.sum(1)
        self.episode_sums += terms
        if self._climb_on:                                  # after stairs_climb has paid this step
            self.climb_best = np.maximum(self.climb_best, self._ground_under_wheels())

        time_out = self.episode_step >= self.max_episode_length
        terminated = self._terminated() | unstable
        done = terminated | time_out
        time_out &= ~terminated

        # the final privileged state of every robot, before any reset (timeout bootstrapping, WM targets)
        scan = self._height_scan()
        final_priv = self._privileged(self._proprio(clean=True), scan)
        final_priv[unstable] = 0.0

        info = {"time_outs": time_out, "final_privileged": final_priv, "episode": {}, "unstable": unstable,
                "num_unstable": int(unstable.sum())}
        ids = np.flatnonzero(done)
        if len(ids):
            info["episode"] = self._episode_stats(ids)
            self._update_curriculum(ids)
            self._reset_robots(ids)
            self._refresh_state(ids)
            if self._climb_on:
                self.climb_best[ids] = self._ground_under_wheels(ids)
            scan[ids] = self._height_scan(ids)

        resample = np.flatnonzero(self.command_timer >= self.cfg["commands"]["resample_time_s"])
        if len(resample):
            self._resample_commands(resample)
        self._update_heading_command()

        self.last_last_actions = self.last_actions
        self.last_actions = self.actions.copy()
        self.last_joint_vel = self.joint_vel.copy()
        self.last_base_vel_w = self._qvel[:, 0:3].copy()
        obs = self._observe(ids, scan)
        # a robot that goes on has s_{t+1} = the next privileged observation, with the command updated above
        # (resample, heading controller); built before that update, its command entries were one step old
        final_priv[~done] = self.last_obs["privileged"][~done]
        info["terrain_level"] = float(self.terrain_level.mean())
        return obs, reward.astype(np.float32), done, info

    def _physics_step(self, failed: np.ndarray) -> np.ndarray:
        """One mj_step of every healthy simulation; returns the mask of simulations that raised."""
        try:
            if failed.any():
                self.batch.step(ids=np.flatnonzero(~failed))
            else:
                self.batch.step()
        except mjbatch.SimulationError as e:
            bad = np.zeros(self.num_envs, bool)
            bad[np.asarray(e.ids)] = True
            return bad
        return np.zeros(self.num_envs, bool)

    # ------------------------------------------------------------------------------------------
    # State, observations
    # ------------------------------------------------------------------------------------------
    def _refresh_state(self, ids=slice(None)):
        """Derived per-robot quantities from the live arrays, for the robots `ids` (all by default)."""
        qpos, qvel = self._qpos[ids], self._qvel[ids]
        quat = qpos[:, 3:7]
        self.base_pos[ids] = qpos[:, 0:3]
        self.base_quat[ids] = quat
        self.base_lin_vel[ids] = quat_rotate_inverse(quat, qvel[:, 0:3])
        self.base_ang_vel[ids] = qvel[:, 3:6]          # free joint: angular velocity is in the body frame
        self.projected_gravity[ids] = quat_rotate_inverse(quat, self._down[ids])
        self.joint_pos[ids] = qpos[:, self.joint_qpos]
        self.joint_vel[ids] = qvel[:, self.joint_dof]
        self.base_lin_acc[ids] = (qvel[:, 0:3] - self.last_base_vel_w[ids]) / self.dt   # 0 after a reset
        self.wheel_forces[ids] = self._cfrc[ids][:, self.wheel_bodies, 3:6]              # world frame
        self.wheel_contact[ids] = np.linalg.norm(self.wheel_forces[ids], axis=2) > 1.0
        # xpos is from the start of the last substep, like cfrc_ext: take base and wheels from it alike
        xpos = self._xpos[ids]
        rel = xpos[:, self.wheel_bodies] - xpos[:, None, self.base_body]
        for k in range(2):
            self.wheel_pos_b[ids, k] = quat_rotate_inverse(quat, rel[:, k])
        self.wheel_pos_w[ids] = xpos[:, self.wheel_bodies]
        self.terrain_label[ids] = self.terrain.labels[self.terrain_level[ids], self.terrain_type[ids]]

    def _proprio(self, clean: bool) -> np.ndarray:
        sc = self.cfg["observation"]["scales"]
        o = np.concatenate([
            self.base_ang_vel * sc["ang_vel"],                                   # 3
            self.projected_gravity,                                              # 3
            self.commands * np.array([sc["lin_vel_cmd"], sc["ang_vel_cmd"]]),    # 2
            self.joint_pos[:, LEG] - self.default_joint_pos[LEG],                # 6
            self.joint_vel * sc["joint_vel"],                                    # 8
            self.actions,                                                        # 8
        ], 1)
        if not clean and self.cfg["observation"]["noise"]["enabled"]:
            o = o + self.rng.uniform(-1, 1, o.shape) * self._noise_vec
        return o

    def _height_scan(self, ids=slice(None)) -> np.ndarray:
        """clip(base_z - h - nominal height, -1, 1) on the yaw-aligned grid around the robots ids."""
        pos = self.base_pos[ids].astype(np.float32)      # float32: 187 points per robot, half the cost
        yaw = yaw_of(self.base_quat[ids]).astype(np.float32)
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        px, py = self._scan_x, self._scan_y
        h = self.terrain.height_at(pos[:, :1] + c * px - s * py, pos[:, 1:2] + s * px + c * py)
        return np.clip(pos[:, 2:3] - h - np.float32(self.nominal_height), -1.0, 1.0)

    def _privileged(self, proprio_clean, scan) -> np.ndarray:
        sc = self.cfg["observation"]["scales"]
        ground = self.terrain.height_at(self.base_pos[:, 0], self.base_pos[:, 1])
        dyn = np.concatenate([self.friction[:, None], self.restitution[:, None], self.added_mass[:, None],
                              self.com_offset, self.motor_strength[:, None], self.kp_factor[:, None],
                              self.kd_factor[:, None]], 1)
        return np.concatenate([
            proprio_clean,                                                       # 30
            self.base_lin_vel * sc["lin_vel"],                                   # 3
            (self.base_pos[:, 2] - ground)[:, None],                             # 1
            scan,                                                                # nx * ny
            self.wheel_forces.reshape(-1, 6) * sc["contact_force"],              # 6
            dyn,                                                                 # 9
        ], 1).astype(np.float32)

    def _observe(self, reset_ids, scan) -> dict:
        clean = self._proprio(clean=True)
        obs = self._proprio(clean=False).astype(np.float32)
        self.obs_history[:, :-1] = self.obs_history[:, 1:]
        self.obs_history[:, -1] = obs
        if len(reset_ids):   # a fresh episode's history is its first observation repeated
            self.obs_history[reset_ids] = obs[reset_ids, None]
        self.last_obs = {"obs": obs, "obs_history": self.obs_history.copy(),
                         "privileged": self._privileged(clean, scan)}
        return self.get_observations()

    def get_observations(self) -> dict:
        """A copy of the observation dict returned by the last reset() or step()."""
        return {k: v.copy() for k, v in self.last_obs.items()}

    # ------------------------------------------------------------------------------------------
    # Rewards (Table III). Each returns the unweighted term (N,); the weight is in config.
    # ------------------------------------------------------------------------------------------
    def _reward_tracking_lin_vel(self):
        # v_xy in the base frame against (v_x^cmd, 0): a wheeled biped cannot strafe, so the lateral
        # command of Table IV's v_xy is fixed at 0 and lateral slip is penalized by this term.
        err = np.square(self.base_lin_vel[:, 0] - self.commands[:, 0]) + np.square(self.base_lin_vel[:, 1])
        return np.exp(-self.cfg["rewards"]["tracking_coef"] * err)

    def _reward_tracking_ang_vel(self):
        return np.exp(-self.cfg["rewards"]["tracking_coef"] * np.square(self.base_ang_vel[:, 2] - self.commands[:, 1]))

    def _reward_orientation(self):
        return np.linalg.norm(self.projected_gravity[:, :2], axis=1)     # ||g_xy||_2, not squared (Table III)

    def _reward_torques(self):
        return np.sum(np.square(self.torques), axis=1)

    def _reward_dof_acc(self):
        return np.sum(np.square((self.joint_vel - self.last_joint_vel) / self.dt), axis=1)

    def _reward_action_rate(self):
        return np.sum(np.square(self.actions - self.last_actions), axis=1)

    def _reward_action_smoothness(self):
        return np.sum(np.square(self.actions - 2 * self.last_actions + self.last_last_actions), axis=1)

    def _reward_feet_distance(self):
        gap = np.abs(self.wheel_pos_b[:, 0, 1] - self.wheel_pos_b[:, 1, 1])
        return np.abs(gap - self.cfg["rewards"]["feet_distance_target"])

    def _reward_no_fly(self):
        # Table III: n^nf "counts total wheel lift-off events"; as written, we count the wheels that
        # are off the ground at this step (0, 1 or 2), so a longer flight costs more.
        return np.sum(~self.wheel_contact, axis=1).astype(np.float64)

    def _reward_joint_pos_bias(self):
        return np.linalg.norm(self.joint_pos[:, LEG] - self.default_joint_pos[LEG], axis=1)

    def _reward_leg_pos_bias(self):
        # both legs share sign conventions (robot.xml), so q_left - q_right is zero for a symmetric pose
        return np.linalg.norm(self.joint_pos[:, LEFT_LEG] - self.joint_pos[:, RIGHT_LEG], axis=1)

    def _reward_hip_rate(self):
        # Table III gives this term a positive weight (+0.1), which rewards hip angles above 0.05 rad;
        # implemented as written.
        return np.linalg.norm(np.maximum(0.0, self.joint_pos[:, HIP] - self.cfg["rewards"]["hip_rate_threshold"]), axis=1)

    def _reward_stairs_air_time(self):
        # Stepping aid, not in Table III (README "Choices"; weight 0 = the paper): on stairs-up tiles,
        # while v_x is commanded, each touchdown pays its flight time above air_time_min, capped at
        # air_time_max (legged_gym's feet_air_time, positive part). A vertical riser needs a lifted wheel.
        r = self.cfg["rewards"]
        paid = np.clip(self.touchdown_air_time - r["air_time_min"], 0.0, r["air_time_max"] - r["air_time_min"])
        return paid.sum(1) * self._stepping_aid_on()

    def _reward_stairs_clearance(self):
        # Stepping aid, not in Table III (README "Choices"; weight 0 = the paper): on stairs-up tiles,
        # while v_x is commanded, each wheel off the ground earns its height above the terrain under its
        # centre, up to clearance_max and divided by it (0..2 per robot): a riser h needs h of clearance.
        r = self.cfg["rewards"]
        h = self.wheel_pos_w[..., 2] - self.wheel_radius - self._wheel_ground()
        lifted = np.clip(h, 0.0, r["clearance_max"]) / r["clearance_max"] * ~self.wheel_contact
        return lifted.sum(1) * self._stepping_aid_on()

    def _wheel_ground(self, ids=slice(None)) -> np.ndarray:
        """(n, 2) m, the terrain height under each wheel's centre (robots `ids`)."""
        w = self.wheel_pos_w[ids]
        return self.terrain.height_at(w[..., 0], w[..., 1])

    def _ground_under_wheels(self, ids=slice(None)) -> np.ndarray:
        """(n,) m, the lower of the terrain heights under the two wheels' centres: a wheel's centre is over a
        tread only once that wheel has climbed its riser."""
        return self._wheel_ground(ids).min(1)

    def _reward_stairs_climb(self):
        # Stepping aid, not in Table III (README "Choices"; weight 0 = the paper): on stairs-up tiles, while v_x
        # is commanded, the height (m) by which the ground under both wheels rises above its highest so far in
        # this episode (climb_best, a ratchet), per second; weight x dt x this = weight x metres climbed. A
        # climb pays once, whether or not the robot falls after it.
        gain = np.maximum(self._ground_under_wheels() - self.climb_best, 0.0)
        return gain / self.dt * self._stepping_aid_on()

    def _reward_stairs_hop_ref(self):
        # Stepping aid, not in Table III (README "Choices"; weight 0 = the paper): a reference hop for a box
        # riser, as knee angles by the distance d from a wheel's front to the riser ahead of it (riser_distance):
        # crouch, extend, then tuck until the wheel is over the riser. Each wheel in a zone earns
        # exp(-((q_knee - q_ref) / hop_ref_sigma)^2) (0..2 per robot). Zones and angles come from a scripted
        # hop over the shipped teacher that lands on 12 cm box treads (README "Results").
        r = self.cfg["rewards"]
        d = self.riser_distance(r["hop_ref_lookahead"], r["hop_ref_min_rise"])
        ref = hop_reference(d, r["hop_ref_zones"], r["hop_ref_knee"])
        in_zone = ~np.isnan(ref)
        err = np.where(in_zone, self.joint_pos[:, KNEE] - np.nan_to_num(ref), 0.0)
        return (in_zone * np.exp(-np.square(err / r["hop_ref_sigma"]))).sum(1) * self._stepping_aid_on()

    def hop_ref_actions(self) -> np.ndarray:
        """(N, 8) actions of the reference hop (rewards.hop_ref_*) where the stepping aids are on: both knees at
        hop_reference of the leading wheel's riser distance (a symmetric hop), both hips at -knee / 2, which keeps
        the wheel under the hip (both links 0.22 m), plus the zone's hop_ref_lean; NaN elsewhere, and always for
        abad and wheels."""
        r, scale = self.cfg["rewards"], self.cfg["control"]["leg_action_scale"]
        d = self.riser_distance(r["hop_ref_lookahead"], r["hop_ref_min_rise"]).min(1)
        q = np.where(self._stepping_aid_on(), hop_reference(d, r["hop_ref_zones"], r["hop_ref_knee"]), np.nan)
        lean = hop_reference(d, r["hop_ref_zones"], r["hop_ref_lean"])      # NaN q makes the hips NaN too
        out = np.full((self.num_envs, 8), np.nan)
        for knee, hip in zip(KNEE, HIP):
            out[:, knee] = (q - self.default_joint_pos[knee]) / scale
            out[:, hip] = (-q / 2 + lean - self.default_joint_pos[hip]) / scale
        return out

    def riser_distance(self, lookahead: float, min_rise: float) -> np.ndarray:
        """(N, 2) m from each wheel's front (centre + radius along the base heading) to the first terrain point
        ahead, within `lookahead`, that stands `min_rise` above the ground under the wheel's centre; the distance
        turns negative while the wheel's front is over the riser, down to -radius when its centre is; inf where none."""
        yaw = yaw_of(self.base_quat)
        fwd = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)[:, None, None, :]          # (N, 1, 1, 2)
        w = self.wheel_pos_w[..., :2]                                                 # (N, 2, 2)
        ground = self._wheel_ground()                                                 # (N, 2)
        ahead = np.arange(-self.wheel_radius, lookahead + 1e-9, RISER_SAMPLE)         # m past the wheel's front
        pts = w[:, :, None, :] + (self.wheel_radius + ahead)[None, None, :, None] * fwd   # (N, 2, K, 2)
        rise = self.terrain.height_at(pts[..., 0], pts[..., 1]) - ground[..., None] > min_rise
        first = np.argmax(rise, axis=2)
        return np.where(rise.any(axis=2), ahead[first], np.inf)

    def _reward_stall(self):
        # Not in Table III (weight 0 = the paper): 1 on the step a stall ends the episode (termination.stall_time_s),
        # so weight x dt is the penalty of one stall (legged_gym's termination term, for stalls only). Without it
        # a stall still pays stall_time_s of rewards before it ends, and a failed climb none.
        return self._stalled().astype(float)

    def _stepping_aid_on(self) -> np.ndarray:
        """Where the stepping aids pay: robots on their tiles (stairs-up, or all with stepping_aids_where:
        everywhere) told to drive (|v_x^cmd| > 0.1 m/s)."""
        return self.aid_tiles & (np.abs(self.commands[:, 0]) > 0.1)

    # ------------------------------------------------------------------------------------------
    # Termination, curriculum, resets
    # ------------------------------------------------------------------------------------------
    def _terminated(self) -> np.ndarray:
        t = self.cfg["termination"]
        contact = np.linalg.norm(self._cfrc[:, self.contact_bodies, 3:6], axis=2).max(1) > t["contact_force"]
        tilt = np.linalg.norm(self.projected_gravity[:, :2], axis=1) > t["max_tilt"]
        return contact | tilt | self._stalled()

    def _stalled(self) -> np.ndarray:
        """Robots whose stall ends their episode at this step (all False with stall_time_s 0, the paper)."""
        t = self.cfg["termination"]["stall_time_s"]
        return self.stall_timer > t if t > 0 else np.zeros(self.num_envs, bool)

    def _update_stall_timer(self):
        """Time since each robot's base last moved stall_distance while told to drive (|v_x^cmd| > 0.1 m/s).

        Not in the paper (stall_time_s 0 = off): in a stairs-practice stage, stopping in front of a riser
        keeps every reward but v_x tracking, and the policies learned to stop there rather than risk a
        fall (README "Results"); ending the episode after a stall makes it cost what a fall costs.
        """
        if self.cfg["termination"]["stall_time_s"] <= 0:    # off (the paper): no per-step work
            return
        dist = np.linalg.norm(self.base_pos[:, :2] - self.stall_anchor, axis=1)
        moved = dist >= self.cfg["termination"]["stall_distance"]
        restart = moved | (np.abs(self.commands[:, 0]) <= 0.1)
        self.stall_anchor[restart] = self.base_pos[restart, :2]
        self.stall_timer = np.where(restart, 0.0, self.stall_timer + self.dt)

    def _episode_stats(self, ids) -> dict:
        length_s = np.maximum(self.episode_step[ids], 1) * self.dt
        stats = {f"rew_{n}": float(np.mean(self.episode_sums[ids, k] / length_s))
                 for k, n in enumerate(self.reward_terms)}
        stats["length_s"] = float(length_s.mean())
        stats["terrain_level"] = float(self.terrain_level[ids].mean())
        lane = ids[self.on_lane[ids]]
        if len(lane):                       # fraction of its lane's flight the base had passed, 0..1
            start, top = self.stairs_start_x[lane], self.stairs_top_x[lane]
            stats["stairs_climbed"] = float(np.clip((self.base_pos[lane, 0] - start) / (top - start), 0, 1).mean())
        field = ids[~self.on_lane[ids]] if self.terrain.mode == "stairs" else ids[:0]
        if len(field) and "tracking_lin_vel" in self.reward_terms:   # flat driving beside the lanes
            k = self.reward_terms.index("tracking_lin_vel")
            stats["field_rew_tracking_lin_vel"] = float(np.mean(self.episode_sums[field, k] / length_s[~self.on_lane[ids]]))
        return stats

    def _update_curriculum(self, ids):
        """Up a level after covering half a tile, down after covering under half the commanded distance."""
        if self.terrain.mode != "curriculum" or not self.cfg["terrain"]["curriculum"]:
            return
        dist = np.linalg.norm(self.base_pos[ids, :2] - self.env_origins[ids, :2], axis=1)
        up = dist > self.cfg["terrain"]["tile_size"] / 2
        down = ~up & (dist < 0.5 * self.commanded_distance[ids])
        level = self.terrain_level[ids] + up - down
        n_levels = self.terrain.origins.shape[0]
        top = level >= n_levels                     # cleared the top level: start again anywhere
        level[top] = self.rng.integers(0, n_levels, top.sum())
        self.terrain_level[ids] = np.maximum(level, 0)

    def terrain_level_by_type(self) -> dict:
        """Mean curriculum level of the robots on each occupied terrain type (a type listed twice is pooled)."""
        out = {}
        for name in dict.fromkeys(self.terrain.types):
            on = np.isin(self.terrain_type, [c for c, t in enumerate(self.terrain.types) if t == name])
            if on.any():                       # fewer robots than columns leaves some types empty
                out[name] = float(self.terrain_level[on].mean())
        return out

    def _randomize(self, ids):
        r = self.cfg["randomization"]
        n = len(ids)
        if r["enabled"]:
            u = lambda key, size=n: self.rng.uniform(*r[key], size)  # noqa: E731
            self.friction[ids] = u("friction")
            self.restitution[ids] = u("restitution")
            self.added_mass[ids] = u("added_base_mass")
            self.com_offset[ids] = np.stack([u("com_x"), u("com_y"), u("com_z")], 1)
            self.motor_strength[ids] = u("motor_strength")
            self.kp_factor[ids] = u("kp_factor")
            self.kd_factor[ids] = u("kd_factor")
        else:
            self.friction[ids] = r["nominal_friction"]
            self.restitution[ids] = r["nominal_restitution"]
        self._write_dynamics(ids)

    def _write_dynamics(self, ids):
        """Write the robots' randomized parameters into their per-simulation model fields."""
        rg = self.robot_geoms
        self._geom_friction[np.ix_(ids, rg, [0])] = self.friction[ids, None, None]
        self._geom_solref[np.ix_(ids, rg, [1])] = restitution_to_dampratio(self.restitution[ids])[:, None, None]
        self._body_mass[ids, self.base_body] = self.base_mass0 + self.added_mass[ids]
        self._body_ipos[ids, self.base_body] = self.body_ipos0 + self.com_offset[ids]
        self.batch.set_const(ids)    # mass and CoM feed derived constants (subtree masses, inertias)

    def _resample_commands(self, ids):
        c, st = self.cfg["commands"], self.cfg["terrain"]["stairs"]
        vx, heading = self.rng.uniform(*c["lin_vel_x"], len(ids)), None
        if c["heading_command"]:
            heading = self.rng.uniform(*c["heading"], len(ids))
        # not in the paper: stairs mode may give the lanes commands of their own (forward, facing the stairs),
        # while the flat field beside them keeps env.commands (Table IV); the draws above keep the RNG stream
        lane = self.on_lane[ids]
        if lane.any() and st["lane_lin_vel_x"] is not None:
            vx[lane] = self.rng.uniform(*st["lane_lin_vel_x"], int(lane.sum()))
        if lane.any() and heading is not None and st["lane_heading"] is not None:
            heading[lane] = self.rng.uniform(*st["lane_heading"], int(lane.sum()))
        self.commands[ids, 0] = vx
        if heading is not None:    # ω_z follows in _update_heading_command, once the new yaw is known
            self.heading_cmd[ids] = heading
        else:
            self.commands[ids, 1] = self.rng.uniform(*c["ang_vel_z"], len(ids))
        self.command_timer[ids] = 0.0

    def _update_heading_command(self):
        """Heading mode: ω_z^cmd = clip(gain · wrap(ψ_cmd − ψ), Table IV's ω_z range), every step.

        With ω_z drawn directly, a robot told to turn drives circles of radius v/ω (1.7 m at 0.5 m/s,
        0.3 rad/s) and never gets the 4 m from its tile centre that promotes it, so the terrain
        curriculum stalled (levels 0-1 on every stairs tile after 290 iterations). Steering toward a
        heading (legged_gym's heading command) turns, then drives straight.
        """
        c = self.cfg["commands"]
        if not c["heading_command"]:
            return
        err = np.angle(np.exp(1j * (self.heading_cmd - yaw_of(self.base_quat))))
        self.commands[:, 1] = np.clip(c["heading_gain"] * err, *c["ang_vel_z"])

    def _reset_robots(self, ids):
        """Fresh state, randomization and command for the robots `ids`; the others are untouched."""
        n = len(ids)
        self._randomize(ids)
        self.env_origins[ids] = self.terrain.origins[self.terrain_level[ids], self.terrain_type[ids]]
        self.batch.reset(ids=ids, keyframe=self.model.keyframe("home").id, stage=int(mujoco.mjtStage.mjSTAGE_NONE))
        qpos = np.tile(self.qpos_home, (n, 1))
        init = self.cfg["init"]
        xy = self.env_origins[ids, :2] + self.rng.uniform(-1, 1, (n, 2)) * init["xy_offset"]
        yaw = self.rng.uniform(*init["yaw"], n)
        if self.terrain.mode == "stairs":      # lanes: start at the lane's start, facing +x
            lane = self.on_lane[ids]
            xy[lane], yaw[lane] = self.env_origins[ids[lane], :2], 0.0
        # spawn above the highest terrain within reach of the wheels
        probe = np.linspace(-0.3, 0.3, 7)
        gx, gy = np.meshgrid(probe, probe, indexing="ij")
        ground = self.terrain.height_at(xy[:, :1] + gx.ravel(), xy[:, 1:] + gy.ravel()).max(1)
        qpos[:, 0:2] = xy
        qpos[:, 2] = ground + self.nominal_height + init["height_margin"]
        qpos[:, 3:7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
        factor = self.rng.uniform(*self.cfg["randomization"]["init_joint_factor"], (n, 1)) \
            if self.cfg["randomization"]["enabled"] else np.ones((n, 1))
        joint = self.default_joint_pos * factor
        joint[:, WHEEL] = 0.0
        qpos[:, 7 + np.arange(8)] = 0.0
        qpos[:, self.joint_qpos] = joint
        self._qpos[ids] = qpos
        self._qvel[ids] = 0.0
        self._ctrl[ids] = 0.0
        self.batch.forward(ids=ids)
        self._time[ids] = 0.0
        self._expected_time[ids] = 0.0
        self.episode_step[ids] = 0
        self.episode_sums[ids] = 0.0
        self.commanded_distance[ids] = 0.0
        self.actions[ids] = 0.0
        self.last_actions[ids] = 0.0
        self.last_last_actions[ids] = 0.0
        self.last_joint_vel[ids] = 0.0
        self.last_base_vel_w[ids] = 0.0
        self.wheel_air_time[ids] = 0.0
        self.stall_anchor[ids] = xy
        self.stall_timer[ids] = 0.0
        self._resample_commands(ids)

    # ------------------------------------------------------------------------------------------
    # Stairs mode geometry, checkpoint state
    # ------------------------------------------------------------------------------------------
    @property
    def stairs_start_x(self):
        return self.terrain.lane_start_x[self.terrain_type]

    @property
    def stairs_top_x(self):
        return self.terrain.lane_top_x[self.terrain_type]

    @property
    def stairs_end_x(self):
        return self.terrain.lane_end_x[self.terrain_type]

    _STATE_ARRAYS = ("commands", "actions", "last_actions", "last_last_actions", "last_joint_vel",
                     "last_base_vel_w", "torques", "episode_step", "command_timer", "heading_cmd", "episode_sums",
                     "commanded_distance", "obs_history", "friction", "restitution", "added_mass",
                     "com_offset", "motor_strength", "kp_factor", "kd_factor", "terrain_level",
                     "env_origins", "_expected_time", "wheel_air_time", "stall_anchor", "stall_timer", "climb_best")
    # absent from older checkpoints: each starts from its reset value
    _STATE_ADDED_LATER = ("wheel_air_time", "stall_anchor", "stall_timer", "climb_best")
    _SIM_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "ctrl", "time")

    def state_dict(self) -> dict:
        """Everything needed to continue exactly: simulation state, per-robot buffers, curriculum, RNG."""
        d = {k: np.array(getattr(self, k)) for k in self._STATE_ARRAYS}
        d["sim"] = {f: np.array(self.batch.bind(f)) for f in self._SIM_FIELDS}
        d["terrain_checksum"] = self._terrain_checksum()
        d["rng"] = json.dumps(self.rng.bit_generator.state)
        d["last_obs"] = self.get_observations()
        d["num_envs"] = self.num_envs
        return d

    def _terrain_checksum(self) -> str:
        boxes = np.array([np.concatenate(b) for b in self.terrain.boxes]).tobytes()
        return hashlib.sha1(self.terrain.heights.tobytes() + boxes).hexdigest()

    def load_state_dict(self, d: dict) -> None:
        """Restore a state_dict() of an environment built with the same config and num_envs."""
        if int(d["num_envs"]) != self.num_envs:
            raise ValueError(f"env state is for {d['num_envs']} robots, this env has {self.num_envs}")
        if d["terrain_checksum"] != self._terrain_checksum():
            raise ValueError("env state was saved on another terrain (different terrain config or seed)")
        for k in self._STATE_ARRAYS:
            if k in d:
                getattr(self, k)[...] = np.asarray(d[k])
            elif k not in self._STATE_ADDED_LATER:
                raise ValueError(f"env state lacks '{k}'")
        self._write_dynamics(np.arange(self.num_envs))
        for f in self._SIM_FIELDS:
            self.batch.bind(f)[...] = np.asarray(d["sim"][f])
        self.batch.forward()
        self.rng.bit_generator.state = json.loads(d["rng"])
        self.last_obs = {k: np.asarray(v).copy() for k, v in d["last_obs"].items()}
        self._refresh_state()


# ----------------------------------------------------------------------------------------------
# Benchmark: raw Batch.step with a fixed PD law vs the full env.step, same model, same process.
# ----------------------------------------------------------------------------------------------
def bench(num_envs: int, seconds: float, overrides=()) -> dict:
    """Robot control steps per second of raw physics and of env.step with random actions.

    Random actions topple a robot within about 0.5 s, and env.step then resets it; a fallen robot
    lying on the ground has several times the contacts of a standing one. So that both loops simulate
    the same mix of standing and falling robots, the raw loop (env.step's PD law on the same kind of
    random targets, and nothing else) restarts every robot from the home pose each 0.5 s, untimed.
    """
    cfg = load_config(None, overrides)["env"]
    env = WheelLeggedEnv(cfg, num_envs, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    actions = lambda: rng.uniform(-1, 1, (num_envs, 8)).astype(np.float32)  # noqa: E731
    home = np.repeat(env.model.keyframe("home").id, num_envs)
    start = env._qpos.copy()

    ctl = env.cfg["control"]
    scale = np.where(np.isin(np.arange(8), WHEEL), ctl["wheel_action_scale"], ctl["leg_action_scale"])

    def raw_step():
        # the same PD law and random targets as env.step's, with nothing else around Batch.step
        target = scale * actions()
        q_target = np.where(np.isin(np.arange(8), WHEEL), 0.0, env.default_joint_pos + target)
        qd_target = np.where(np.isin(np.arange(8), WHEEL), target, 0.0)
        for _ in range(env.decimation):
            q = env._qpos[:, env.joint_qpos]
            qd = env._qvel[:, env.joint_dof]
            env._ctrl[:] = np.clip(env.kp0 * (q_target - q) + env.kd0 * (qd_target - qd),
                                   -env.torque_limit, env.torque_limit)
            env.batch.step()

    def restart():
        env.batch.reset(keyframe=home, stage=int(mujoco.mjtStage.mjSTAGE_NONE))
        env._qpos[:] = start
        env.batch.forward()

    def timed(fn, restart_every=None):
        fn()
        n, busy = 0, 0.0
        while busy < seconds:
            if restart_every and n % restart_every == 0:
                restart()
            t0 = time.perf_counter()
            fn()
            busy += time.perf_counter() - t0
            n += 1
        return n * num_envs / busy

    # time spent inside Batch.step during env.step: the share of env.step that is physics, whatever
    # the states; the rest is our numpy (observations, rewards, PD, resets)
    physics = [0.0]
    physics_step = env._physics_step

    def timed_physics_step(failed):
        t0 = time.perf_counter()
        out = physics_step(failed)
        physics[0] += time.perf_counter() - t0
        return out

    env._physics_step = timed_physics_step
    t0 = time.perf_counter()
    env_sps = timed(lambda: env.step(actions()))
    physics_share = physics[0] / (time.perf_counter() - t0)
    raw_sps = timed(raw_step, restart_every=int(round(0.5 / env.dt)))
    return {"num_envs": num_envs, "raw_steps_per_s": round(raw_sps), "env_steps_per_s": round(env_sps),
            "ratio": round(env_sps / raw_sps, 3), "env_physics_share": round(physics_share, 3)}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", action="store_true", help="benchmark raw physics against env.step")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set env.terrain.mode=flat")
    a = p.parse_args()
    if not a.bench:
        p.error("nothing to do: pass --bench")
    print(json.dumps(bench(a.num_envs, a.seconds, a.set)))
