"""Checkpoint files of train.py (docs/reference.md): write, read, check against an env, rebuild the Agent; --slim."""
import copy
import hashlib
import os
import pickle
import zipfile

import numpy as np
import torch

from config import upgrade_config
from dynawm import Agent, DynaWM, variant_name   # imports run train.py / evaluate.py -> checkpoint -> dynawm

FORMAT_VERSION = 1
STUDENT_NETWORKS = ("student_encoder", "target_encoder", "predictor")   # θˢ, θ̂ˢ, ξ: what --new-student re-draws


def _map_leaves(x, leaf):
    """leaf() of every value in x, through nested dicts, lists and tuples."""
    if isinstance(x, dict):
        return {k: _map_leaves(v, leaf) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_map_leaves(v, leaf) for v in x)
    return leaf(x)


def _saveable_leaf(x):
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x).copy())
    return x.item() if isinstance(x, np.generic) else x


def to_saveable(x):
    """numpy arrays -> tensors and numpy scalars -> python, recursively (torch.load(weights_only=True) safe)."""
    return _map_leaves(x, _saveable_leaf)


def from_saveable(x):
    """Inverse of to_saveable: tensors -> numpy arrays, recursively."""
    return _map_leaves(x, lambda v: v.numpy() if isinstance(v, torch.Tensor) else v)


def robot_sha1() -> str:
    """SHA-1 of robot.xml, so that evaluate.py --compare can tell checkpoints of a changed robot apart."""
    from robot import ROBOT_XML
    with open(ROBOT_XML, "rb") as f:
        return hashlib.sha1(f.read()).hexdigest()


def robot_signature(ckpt: dict) -> dict:
    """What makes two checkpoints the same robot: action/observation interface and actuation."""
    env_cfg = ckpt["config"]["env"]
    return {"obs_layout": [[str(n), int(k)] for n, k in ckpt["obs_layout"]],
            "privileged_layout": [[str(n), int(k)] for n, k in ckpt["privileged_layout"]],
            "num_actions": int(ckpt["num_actions"]),
            "control": copy.deepcopy(env_cfg["control"]),
            "wheel_shape": env_cfg["sim"].get("wheel_shape"),
            "sim_dt": env_cfg["sim"]["dt"], "decimation": env_cfg["sim"]["decimation"],
            "robot_sha1": ckpt.get("robot_sha1")}          # absent in checkpoints older than the field


def make_checkpoint(cfg: dict, agent: Agent, iteration: int, obs_layout, privileged_layout, num_actions: int,
                    trainer: DynaWM = None, rng: dict = None, env_state: dict = None) -> dict:
    """The checkpoint dict; without trainer/rng/env_state it is slim (networks, normalizers, config)."""
    ckpt = {"format_version": FORMAT_VERSION, "config": cfg, "variant": variant_name(cfg),
            "iteration": int(iteration),
            "obs_layout": [[str(n), int(k)] for n, k in obs_layout],
            "privileged_layout": [[str(n), int(k)] for n, k in privileged_layout],
            "num_actions": int(num_actions),
            "robot_sha1": robot_sha1(),
            "model": {name: {k: v.detach().cpu() for k, v in m.state_dict().items()}
                      for name, m in agent.networks().items()}}
    if trainer is not None:
        ckpt["optimizer"] = {k: o.state_dict() for k, o in trainer.optimizers.items()}
    if rng is not None:
        ckpt["rng"] = rng
    if env_state is not None:
        ckpt["env_state"] = to_saveable(env_state)
    return ckpt


def slim_checkpoint(ckpt: dict) -> dict:
    """A copy for shipping: networks, normalizers, config and layouts, without optimizer, RNG, env and anneal state."""
    return {k: v for k, v in ckpt.items() if k not in ("optimizer", "rng", "env_state", "hop_mix_anneal",
                                                       "standup_mix_anneal")}


def save_checkpoint(path: str, ckpt: dict) -> None:
    """Atomic write: a crash leaves either the old file or the new one, never half of one."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str) -> dict:
    """torch.load(weights_only=True) with one-line errors for a missing file, a folder, or a file that is no
    checkpoint."""
    if os.path.isdir(path):
        hint = next((os.path.join(path, n) for n in ("final.pt", "checkpoints/final.pt", "last.pt",
                                                     "checkpoints/last.pt") if os.path.isfile(os.path.join(path, n))), None)
        raise ValueError(f"{path} is a folder, not a checkpoint file" + (f" (did you mean {hint}?)" if hint else ""))
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):                 # torch.save writes a zip archive
        raise ValueError(f"{path} is not a DynaWM checkpoint (not a torch.save zip archive)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, KeyError, ValueError, OSError) as e:
        raise ValueError(f"{path} is not a DynaWM checkpoint (torch.load failed: {type(e).__name__})") from None
    if not isinstance(ckpt, dict) or "format_version" not in ckpt or "model" not in ckpt:
        raise ValueError(f"{path} is not a DynaWM checkpoint (no format_version/model)")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {ckpt['format_version']} is not supported "
                         f"(this code reads format {FORMAT_VERSION})")
    return ckpt


def load_networks(agent: Agent, ckpt: dict, skip: tuple = ()) -> None:
    """Load ckpt["model"] into agent, with a one-line ValueError when they do not match; networks named in
    `skip` keep their fresh initialization (train.py --new-student)."""
    nets = agent.networks()
    if set(nets) - set(skip) != set(ckpt["model"]) - set(skip):
        raise ValueError(f"checkpoint networks {sorted(ckpt['model'])} do not match its config "
                         f"(variant {agent.method} needs {sorted(nets)})")
    for name, m in nets.items():
        if name in skip:
            continue
        try:
            m.load_state_dict(ckpt["model"][name])
        except RuntimeError as e:
            detail = [ln.strip() for ln in str(e).splitlines() if ln.strip()][-1]
            if len(detail) > 120:                        # a list of state-dict keys: the first ones say enough
                detail = detail[:120].rsplit(",", 1)[0] + ", ..."
            hint = " (train.py --new-student starts the student afresh)" if name in STUDENT_NETWORKS else ""
            raise ValueError(f"checkpoint network {name!r} does not match its config: {detail}{hint}") from None


def build_agent(ckpt: dict, device="cpu") -> Agent:
    """The Agent a checkpoint describes, with its weights and normalizer stats loaded."""
    cfg = upgrade_config(ckpt["config"])[0]     # keys added since it was written: config.LEGACY_VALUES
    num_obs = sum(k for _, k in ckpt["obs_layout"])
    num_priv = sum(k for _, k in ckpt["privileged_layout"])
    agent = Agent(cfg, num_obs, num_priv, cfg["env"]["observation"]["history_len"], ckpt["num_actions"])
    load_networks(agent, ckpt)
    return agent.to(device)


def check_layouts(ckpt: dict, env) -> None:
    """ValueError naming the first difference between the checkpoint's observation layouts and env's."""
    for key in ("obs_layout", "privileged_layout"):
        mine = [[str(n), int(k)] for n, k in getattr(env, key)]
        if mine != ckpt[key]:
            diff = next((f"{a} vs {b}" for a, b in zip(ckpt[key], mine) if a != b), f"{len(ckpt[key])} vs {len(mine)} pieces")
            raise ValueError(f"checkpoint {key} does not match this env ({diff})")
    if ckpt["num_actions"] != env.num_actions:
        raise ValueError(f"checkpoint has {ckpt['num_actions']} actions, this env {env.num_actions}")


def load_checkpoint(path: str, device="cpu") -> tuple:
    """(cfg, agent in eval mode, raw checkpoint dict) from a file written by train.py (contract API)."""
    ckpt = read_checkpoint(path)
    return ckpt["config"], build_agent(ckpt, device).eval(), ckpt


def main(argv=None) -> None:
    """CLI: --slim IN OUT writes the shipping copy of a checkpoint (slim_checkpoint)."""
    import argparse
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slim", nargs=2, metavar=("IN", "OUT"), required=True,
                   help="write a slim copy of checkpoint IN to OUT")
    args = p.parse_args(argv)
    save_checkpoint(args.slim[1], slim_checkpoint(read_checkpoint(args.slim[0])))
    print(f"wrote {args.slim[1]}")


if __name__ == "__main__":
    main()
