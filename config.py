"""Config: config.yaml holds the defaults; a config file or a --set override may only change keys that exist there.

`load_config` reads a run's config; `upgrade_config` fills in the keys that a checkpoint written before they existed
lacks (LEGACY_VALUES); WheelLeggedEnv merges its `env` section onto `default_env_config()`.
"""

from __future__ import annotations

import copy
import os

import yaml

DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "config.yaml")


class ConfigError(ValueError):
    """A config key that does not exist, a malformed override, or a range with low > high."""


# [low, high] ranges; a range with low > high is an error that names it.
RANGE_KEYS = tuple("env." + k for k in (
    "commands.lin_vel_x", "commands.ang_vel_z", "init.yaw", "terrain.step_height",
    "terrain.stairs.lane_lin_vel_x", "terrain.stairs.lane_heading",
    "terrain.discrete_block_size", "observation.height_scan.x", "observation.height_scan.y",
    *(f"randomization.{r}" for r in ("added_base_mass", "com_x", "com_y", "com_z", "friction", "restitution",
                                     "kp_factor", "kd_factor", "motor_strength", "init_joint_factor"))))


def check_ranges(cfg: dict, prefix: str = "") -> None:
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
    check_ranges(cfg)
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
