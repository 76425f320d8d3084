"""Terrain: one height field, a grid of tiles (rows = difficulty levels, columns = types) or stairs lanes (§IV-A).

`Terrain` builds the heights and spawn points, answers `height_at`, and adds the height field (and, for stairs
geometry: boxes, solid steps) to the robot's MuJoCo spec.
"""

from __future__ import annotations

import mujoco
import numpy as np

from config import ConfigError

TERRAIN_TYPES = ("flat", "slope", "stairs_up", "stairs_down", "discrete", "rough")


def flat_world(cfg: dict) -> dict:
    """The terrain config, with flat mode's border widened so that no robot drives off the ground in one episode.

    Flat mode is one tile with `border` around it. A robot told to drive straight covers up to
    max|v_x| * episode_length_s (16 m for Table IV's 0.8 m/s over 20 s), and at the map's edge it falls
    into the void: with the 5 m border, robots with a forward-only command (the stairs recipe's
    0.3-0.6 m/s, heading 0) left the 9 m half-map after 16-20 s and were counted as falls (docs/choices.md).
    1.5x the command covers a robot that overshoots it. The other modes keep their border.
    """
    t = cfg["terrain"]
    if t["mode"] != "flat":
        return t
    reach = 1.5 * max(abs(v) for v in cfg["commands"]["lin_vel_x"]) * cfg["episode_length_s"] + cfg["init"]["xy_offset"]
    return {**t, "border": max(t["border"], float(np.ceil(reach - t["tile_size"] / 2)))}   # whole m: exact at 0.5 m spacing


class Terrain:
    """Height samples `heights[ix, iy]` at x = x0 + ix*hs, y = y0 + iy*hs (metres).

    Per tile (level, type): `origins` (spawn point, x y z) and `labels` (step height, 0 off stairs);
    `types` names the columns (terrain types, or the lanes in stairs mode).
    """

    def __init__(self, cfg: dict, rng: np.random.Generator):
        self.mode = cfg["mode"]
        self._min4 = None
        self.boxes = []                # (centre xyz, half sizes xyz) of solid boxes MuJoCo collides with
        self.box_column = []           # stairs mode: the column (lane) of each box, for per-robot collision filtering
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
        self.riser_x = np.full((len(types), 1), np.inf)     # no lanes: risers_passed is 0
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
        box_column = []
        # each column's world alone (height_at with `column`): its own lane's profile across the lane, flat ground
        # elsewhere; the flat field's columns see flat ground everywhere. Min over neighbouring samples, as height_at.
        self._column_min2 = np.zeros((n_cols, nx - 1), np.float32)
        self._column_y = np.full((n_cols, 2), np.nan)      # y extent of each column's lane; NaN: no lane
        # x of each lane's risers, +inf padded (and all +inf on the flat field): the risers a wheel has passed
        self.riser_x = np.full((n_cols, max(ln["num_steps"] for ln in lanes)), np.inf)
        for i, (edges, tops, top_x, lane) in enumerate(profiles):
            y_half = lane_w / 2
            for k, (x0, top) in enumerate(zip(edges, tops)):
                x1 = edges[k + 1] if k + 1 < len(edges) else length
                # solid from 0.1 m under the ground up to the tread
                boxes.append((((x0 + x1) / 2, self.lane_y[i], (top - 0.1) / 2),
                              ((x1 - x0) / 2, y_half, (top + 0.1) / 2)))
                box_column.append(i)
                if lane["lip"] > 0:   # one height-map sample wide, as in the height map
                    boxes.append(((x0 + hs / 2, self.lane_y[i], top + lane["lip"] / 2),
                                  (hs / 2, y_half, lane["lip"] / 2)))
                    box_column.append(i)
            # a step's rise sits at its edge: samples at x >= edge take that step's height
            idx = np.searchsorted(edges, xs + 1e-9, side="right") - 1
            prof = np.where(idx >= 0, tops[np.clip(idx, 0, None)], 0.0)
            # a raised lip, one sample wide, on the nosing of every step (irregular stairs, §IV-D)
            prof[np.searchsorted(xs, edges - 1e-9)] += lane["lip"]
            j0 = nb + int(round(i * lane_w / hs))
            self.heights[:, j0:j0 + int(round(lane_w / hs)) + 1] = prof[:, None]
            self._column_min2[i] = np.minimum(prof[:-1], prof[1:])
            self.riser_x[i, :len(edges)] = edges
            self._column_y[i] = (i * lane_w, (i + 1) * lane_w)
            self.lane_start_x[i], self.lane_top_x[i] = edges[0], top_x
            self.origins[0, i] = (cfg["start_x"], self.lane_y[i], 0.0)
            self.labels[0, i] = lane["riser"]
        self.types = [f"lane{i}" for i in range(len(lanes))] + ["flat_field"] * n_field
        if self.geometry == "boxes":
            self.boxes, self.box_column = boxes, box_column

    # -- queries -------------------------------------------------------------------------------
    def height_at(self, x: np.ndarray, y: np.ndarray, column: np.ndarray = None) -> np.ndarray:
        """Terrain height under points (any shape), the minimum of the 2 x 2 surrounding samples.

        In stairs mode `column` (one per leading index of x, e.g. each robot's terrain_type) gives the height in
        that column's world alone: its own lane across the lane's width, flat ground everywhere else (flat
        everywhere for the flat field). A robot's scan then never sees the lane beside it, as its simulation never
        collides with it (env.py); without `column`, the shared map of every lane.
        """
        if column is not None and self.mode == "stairs":
            col = np.asarray(column).reshape(np.shape(column) + (1,) * (np.ndim(x) - np.ndim(column)))
            n = self._column_min2.shape[1]
            i = np.clip(((x - self.x0) / self.hs).astype(np.int64), 0, n - 1)
            lo, hi = self._column_y[col, 0], self._column_y[col, 1]
            return np.where((y >= lo) & (y <= hi), self._column_min2[col, i], np.float32(0.0))
        if self._min4 is None:   # min over each 2 x 2 block, once: one gather per query point
            h = self.heights
            self._min4 = np.minimum(np.minimum(h[:-1, :-1], h[1:, :-1]), np.minimum(h[:-1, 1:], h[1:, 1:]))
        nx, ny = self._min4.shape
        i = np.clip(((x - self.x0) / self.hs).astype(np.int64), 0, nx - 1)
        j = np.clip(((y - self.y0) / self.hs).astype(np.int64), 0, ny - 1)
        return self._min4.ravel()[i * ny + j]

    def other_lanes_boxes(self, columns: np.ndarray) -> tuple:
        """Stairs mode, box steps: (the box geoms' names, (N, boxes) bool: box k is of another lane than column n's).
        A simulation that ignores those collides with its own lane alone (the flat field's with none); a height
        field (stairs geometry heightfield) is one shared geom, where a wheel past its lane's edge still meets the
        neighbour."""
        names = [f"step{k}" for k in range(len(self.box_column))]
        return names, np.asarray(self.box_column, np.int64)[None, :] != np.asarray(columns)[:, None]

    def risers_passed(self, columns: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(N,) risers of each column's lane at x < `x` (a wheel centre past a riser's x stands on that tread or
        beyond: it cannot be inside the step); 0 on the flat field."""
        return (self.riser_x[columns] < np.asarray(x)[:, None]).sum(1)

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
