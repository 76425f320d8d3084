"""The in-training check (runner.check_interval): teacher and deployed student, in the training process, on the trials
that tell whether a run climbs, still drives and gets up: reach the top of 12 and 16 cm box stairs on 26 and 32 cm
treads, one 20 s episode on flat ground under Table IV's full commands, and the stand-up test from each of §IV-A's four
lying states (recovery.py). Noise on, 16 robots a stairs cell, 32 on flat ground, 8 per lying state;
evaluate.py's protocol and runners (its `--quick` numbers come from the same code), so a column of metrics.csv and a
quick evaluation of the saved checkpoint agree in kind. Not in the paper: a training log.

Its columns: check_<policy>_<riser cm>cm_<tread cm>cm (success %, the top reached), check_<policy>_flat_vx (v_x
tracking, fraction of its maximum), check_<policy>_flat_fell (%) and check_<policy>_standup (% upright within
5 s, over the four states). evaluate.py is imported inside the function:
evaluate imports torch, mujoco and matplotlib lazily, and train.py only needs it when a check runs.

The same check of saved checkpoints, one line each (for screens, with more robots a stairs cell):

    python checks.py CKPT [CKPT ...] [--agents 64] [--policy student]
"""
from __future__ import annotations

import numpy as np

CHECK = {"risers_m": [0.12, 0.16], "treads_m": [0.26, 0.32], "stairs_agents": 16, "flat_agents": 32,
         "standup_agents": 8, "seed": 7}


def _cell(policy: str, riser: float, tread: float) -> str:
    return f"check_{policy}_{100 * riser:.0f}cm_{100 * tread:.0f}cm"


def check_columns(policies) -> list:
    """The metrics.csv columns of a check of `policies` ('teacher', 'student'), in order."""
    cols = []
    for p in policies:
        cols += [_cell(p, r, t) for t in CHECK["treads_m"] for r in CHECK["risers_m"]]
        cols += [f"check_{p}_flat_vx", f"check_{p}_flat_fell", f"check_{p}_standup"]
    return cols


def policies_of(agent) -> list:
    """The policies a variant has: the teacher (privileged encoder) and the deployed student, where it has them."""
    return [p for p, enc in (("teacher", agent.teacher_encoder), ("student", agent.student_encoder)) if enc is not None]


def training_check(agent, cfg_env: dict, layouts: dict, policies=None, stairs_agents: int = None) -> dict:
    """One check of the agent as it stands (no gradient, no normalizer update): a dict of check_columns.
    `policies` (default: policies_of(agent)) and `stairs_agents` (default: CHECK's) for the command line.

    `layouts`: the env's obs_layout, privileged_layout and num_actions (what evaluate.make_env checks against). The
    physics uses the training's env.sim.nthread, so that a training beside another keeps to its cores.
    """
    import config
    import evaluate
    import recovery
    from metrics import OUTCOME_SUCCESS
    from report import PROTOCOL, grid_lanes
    lanes = grid_lanes(CHECK["risers_m"], CHECK["treads_m"])
    table4 = config.default_env_config()["commands"]
    threads = (f"env.sim.nthread={cfg_env['sim']['nthread']}",)
    flat = threads + (f"env.commands.lin_vel_x={table4['lin_vel_x']}", f"env.commands.heading={table4['heading']}",
                      f"env.commands.ang_vel_z={table4['ang_vel_z']}")
    out = {}
    for policy in policies or policies_of(agent):
        res = evaluate.run_stairs(agent, policy, layouts, cfg_env, lanes, stairs_agents or CHECK["stairs_agents"],
                                  PROTOCOL["command_vx_m_s"], CHECK["seed"], noise=True, overrides=threads)
        for i, lane in enumerate(lanes):
            won = res["outcome"][res["lane"] == i] == OUTCOME_SUCCESS
            out[_cell(policy, lane["riser"], lane["tread"])] = 100.0 * float(won.mean())
        f = evaluate.flat_means(evaluate.run_flat(agent, policy, layouts, cfg_env, CHECK["flat_agents"],
                                                  CHECK["seed"], noise=True, overrides=flat))
        out[f"check_{policy}_flat_vx"] = round(f["tracking_lin_vel"], 4)
        out[f"check_{policy}_flat_fell"] = f["fell"]
        stood = [recovery.run_recovery(agent, policy, layouts, cfg_env, st, CHECK["standup_agents"], CHECK["seed"],
                                       noise=True, overrides=threads)["success"]
                 for st in PROTOCOL["recovery"]["states"]]
        out[f"check_{policy}_standup"] = 100.0 * float(np.concatenate(stood).mean())
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in out.items() if np.isfinite(v)}


def main(argv=None) -> int:
    """CLI: the in-training check of saved checkpoints, one line of columns each."""
    import argparse
    import torch
    import checkpoint
    from config import upgrade_config
    p = argparse.ArgumentParser(description="The in-training check (checks.py) of saved checkpoints.")
    p.add_argument("checkpoints", nargs="+", metavar="CKPT")
    p.add_argument("--agents", type=int, default=CHECK["stairs_agents"], help="robots a stairs cell (default 16)")
    p.add_argument("--policy", choices=("teacher", "student"), help="default: each the checkpoint has")
    a = p.parse_args(argv)
    if a.agents < 1:
        p.error(f"--agents must be >= 1, got {a.agents}")
    torch.set_num_threads(1)
    ckpts = {}
    for path in a.checkpoints:          # every file read before the first check runs
        try:
            ckpts[path] = checkpoint.read_checkpoint(path)
        except (OSError, ValueError) as e:
            p.error(str(e))
    for path, ckpt in ckpts.items():
        agent = checkpoint.build_agent(ckpt).eval()
        cfg_env = upgrade_config(ckpt["config"])[0]["env"]
        cfg_env["sim"]["nthread"] = 1
        cols = training_check(agent, cfg_env, ckpt, [a.policy] if a.policy else None, a.agents)
        print(path, ckpt["iteration"], " ".join(f"{k}={v}" for k, v in cols.items()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
