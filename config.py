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

# Keys whose config.yaml value is null: the type a value must have (null stays allowed), and keys that may be null
NULLABLE = {"runner.iterations": int, "runner.max_wall_min": float, "runner.schedule": str,
            "algorithm.desired_kl": float, "env.terrain.stairs.lane_lin_vel_x": list,
            "env.terrain.stairs.lane_heading": list}
# Allowed values of numeric keys: (low, high, low included, high included); None = unbounded
_UNIT, _POS, _NONNEG, _ONE_UP = (0.0, 1.0, True, True), (0.0, None, False, None), (0.0, None, True, None), \
    (1, None, True, None)
BOUNDS = {
    **{f"algorithm.{k}": _UNIT for k in ("tau", "gamma", "gae_lambda", "hop_mix", "hop_mix_gate",
                                         "standup_mix", "standup_mix_gate", "standup_bc_tilt",
                                         "standup_aid_tilt", "standup_sil_fastest")},
    **{f"algorithm.{k}": _POS for k in ("clip_eps", "max_grad_norm", "desired_kl", "standup_std_scale",
                                        "standup_sil_window_s")},
    **{f"algorithm.{k}": _NONNEG for k in ("entropy_coef", "lambda_mse", "lambda_action", "lambda_roa",
                                           "hop_bc_coef", "standup_bc_coef", "standup_blend_s", "standup_noise_hold_s",
                                           "standup_sil_coef", "standup_sil_max_s",
                                           "hop_bc_anchor", "student_epochs", "lr_ppo", "lr_wm", "lr_student",
                                           "lr_hop_bc")},
    **{f"algorithm.{k}": _ONE_UP for k in ("num_epochs", "num_minibatches", "student_minibatches", "student_every",
                                           "num_steps", "standup_sil_capacity", "standup_sil_batch")},
    **{f"runner.{k}": _ONE_UP for k in ("num_envs", "iterations", "save_interval", "pc_corr_samples")},
    **{f"runner.{k}": _NONNEG for k in ("pc_corr_interval", "torch_threads", "check_interval")},
    "runner.max_wall_min": _POS,
    **{f"env.{k}": _POS for k in ("sim.dt", "episode_length_s", "commands.resample_time_s", "terrain.tile_size",
                                  "terrain.horizontal_scale", "terrain.stairs.horizontal_scale",
                                  "terrain.stairs.flat_field_size", "terrain.stairs.lane_width")},
    **{f"env.{k}": _NONNEG for k in ("sim.nthread", "observation.noise.level", "commands.heading_gain",
                                     "termination.stall_time_s", "terrain.stairs.flat_field_columns",
                                     "termination.down_time_s", "init.fallen_offset", "rewards.hop_ref_brake_s")},
    "env.init.fallen_prob": _UNIT,
    "policy.standup_actor_tilt": _UNIT,
    **{f"env.{k}": _ONE_UP for k in ("sim.decimation", "observation.history_len", "terrain.num_levels")},
    **{f"policy.{k}": _POS for k in ("init_std", "obs_clip")},
    "policy.latent_dim": _ONE_UP,
}


def _checked(key: str, old, v):
    """`v` for config key `key` (config.yaml value `old`) checked against old's type and BOUNDS, one line if not.
    An int where a float stands becomes a float, and so does a number YAML left as a string ('1e-3')."""
    kind = NULLABLE.get(key, type(old))
    if v is None:
        if old is None or key in NULLABLE:
            return v
        raise ConfigError(f"{key}={v!r}: expected {kind.__name__}, got null")
    if old is None and key not in NULLABLE:
        return copy.deepcopy(v)
    if kind is float and isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            pass
    if kind is bool and not isinstance(v, bool) or kind is not bool and isinstance(v, bool) \
            or kind is int and not isinstance(v, int) \
            or kind is float and not isinstance(v, (int, float)) or kind in (str, list) and not isinstance(v, kind):
        name = {"bool": "true or false", "int": "an integer", "float": "a number", "str": "a string",
                "list": "a list"}.get(kind.__name__, kind.__name__)
        raise ConfigError(f"{key}={v!r}: expected {name}" + (" (quote YAML's on/off/yes/no: 'off')"
                                                               if kind is str and isinstance(v, bool) else ""))
    if kind is float:
        v = float(v)
    if isinstance(old, list) and old and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in old) \
            and not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"{key}={v!r}: expected a list of numbers")
    if key in BOUNDS:
        lo, hi, lo_in, hi_in = BOUNDS[key]
        if (lo is not None and (v < lo or (v == lo and not lo_in))) or (hi is not None and (v > hi or (v == hi and not hi_in))):
            rng = f"{'[' if lo_in else '('}{lo}, {hi if hi is not None else '∞'}{']' if hi_in else ')'}"
            raise ConfigError(f"{key}={v!r}: must lie in {rng}")
    return copy.deepcopy(v)


def merge_config(base: dict, override: dict, prefix: str = "", strict: bool = False) -> dict:
    """Return base updated by override; every key of override must exist in base (but in OPEN_SECTIONS). `strict`
    (a config file, a --set) also checks each value against the type of the value it replaces and BOUNDS."""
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
            out[k] = merge_config(out[k], v, key + ".", strict)
        else:
            out[k] = _checked(key, out[k], v) if strict and not key.startswith(OPEN_SECTIONS) else copy.deepcopy(v)
    return out


def apply_overrides(cfg: dict, overrides) -> dict:
    """Apply "a.b.c=value" strings (value parsed as YAML) to cfg; an unknown key, or a value of the wrong type or
    out of BOUNDS, raises ConfigError naming the key."""
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value")
        key, raw = item.split("=", 1)
        try:
            nested = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"override '{item}': the value is not YAML ({str(e).splitlines()[0]})") from None
        for part in reversed(key.strip().split(".")):
            nested = {part: nested}
        cfg = merge_config(cfg, nested, strict=True)
    return cfg


def load_config(path: str | None = DEFAULT_CONFIG, overrides=()) -> dict:
    """Defaults from the repository's config.yaml, merged with the YAML at `path`, then `overrides`."""
    with open(DEFAULT_CONFIG) as f:
        cfg = yaml.safe_load(f)
    if path and os.path.abspath(path) != DEFAULT_CONFIG:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"config file not found: {path}")
        with open(path) as f:
            cfg = merge_config(cfg, yaml.safe_load(f) or {}, strict=True)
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
    "algorithm.hop_mix_gate": 0.0,            # a linear anneal
    "env.terrain.stairs.flat_field_columns": 0,   # no flat field beside the lanes
    "env.terrain.stairs.flat_field_size": CURRENT,
    "env.terrain.stairs.lane_lin_vel_x": None,    # the lanes drove env.commands
    "env.terrain.stairs.lane_heading": None,
    "runner.schedule": None,                  # one stage to runner.iterations
    "schedules": CURRENT,
    "env.init.fallen_prob": 0.0,              # every robot started upright
    "env.init.fallen_states": CURRENT,        # unused when fallen_prob is 0
    "env.init.fallen_offset": CURRENT,
    "env.init.fallen_on_lanes": True,         # fallen starts on every terrain
    "env.termination.down_time_s": 0.0,       # a fall ended the episode at once
    "runner.check_interval": 0,               # no in-training check
    "policy.student_encoder_type": "mlp",     # the flattened-history MLP
    "policy.tcn": CURRENT,                    # unused with an mlp student encoder
    "env.rewards.hop_ref_cue": "distance",    # the reference hop began by its distance zones
    "env.rewards.hop_ref_touch": CURRENT,     # unused with the distance cue
    "env.rewards.hop_ref_times": CURRENT,
    "env.rewards.hop_ref_wheel": [],          # the policy drove the wheels under the reference hop
    "env.rewards.hop_ref_brake_s": 0.0,       # no brake after a contact hop's landing
    "env.rewards.hop_ref_brake_wheel": CURRENT,
    "env.rewards.upright_gate": "none",       # every term paid lying down too
    "env.rewards.scales.standup_track": 0.0,  # no stand-up tracking reward
    "env.rewards.standup_track_ref": CURRENT,     # unused when the term weighs 0
    "env.rewards.standup_track_sigma": CURRENT,
    "algorithm.lambda_action": 0.0,           # the student learned from L_moment + λ·L_mse alone
    "algorithm.lambda_roa": 0.0,              # θᵗ learned from PPO and L_pred alone
    "algorithm.standup_mix": 0.0,             # no reference stand-up
    "algorithm.standup_mix_iterations": CURRENT,   # unused when standup_mix is 0
    "algorithm.standup_ref": CURRENT,
    "algorithm.standup_bc_coef": 0.0,         # no stand-up imitation
    "algorithm.standup_mix_gate": 0.0,
    "algorithm.standup_bc_tilt": 0.0,
    "algorithm.standup_blend_s": 0.0,
    "algorithm.standup_noise_hold_s": 0.0,    # i.i.d. exploration noise per step
    "algorithm.standup_std_scale": 1.0,       # one σ for every robot
    "algorithm.standup_sil_coef": 0.0,        # no self-imitation of stand-ups
    "algorithm.standup_aid_tilt": 0.0,        # the stand-up aids on every robot that is down
    "policy.standup_actor_tilt": 0.0,         # one actor
    "env.rewards.orientation_past_horizontal": False,   # Table III's ||g_xy|| upside down too
    "algorithm.standup_sil_window_s": CURRENT,    # unused when the term weighs 0
    "algorithm.standup_sil_max_s": CURRENT,
    "algorithm.standup_sil_fastest": CURRENT,
    "algorithm.standup_sil_capacity": CURRENT,
    "algorithm.standup_sil_batch": CURRENT,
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
            # profiles and schedules are named entries: a config has those of its version, not every later one
            elif isinstance(v, dict) and isinstance(have[k], dict) and k not in ("profiles", "schedules"):
                yield from missing(v, have[k], f"{prefix}{k}.")
    gaps = list(missing(reference, cfg, ""))
    if gaps:
        raise ConfigError(f"config lacks keys {gaps}: written by an incompatible version of this code")
    return cfg, filled


def default_env_config() -> dict:
    """The `env` section of the repository's config.yaml."""
    return load_config(None)["env"]


def check_output_dir(path: str, flag: str, given: str = None) -> None:
    """ConfigError, before any work, where `path` cannot become a folder to write into; the message names the
    flag and what was `given` (default: path)."""
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ConfigError(f"{flag} {given or path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {given or path}: {probe} is not writable")
