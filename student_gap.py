"""Where the deployed student departs from its teacher on the stairs (not in the paper: a diagnostic of the student).

The student drives box stairs as in the stairs test (evaluate.run_stairs: the scene, the command, noise on). At every
step of a robot still undecided, with both encoders on the same state, it records the latent gap ‖zˢ − zᵗ‖²
(L_mse's per-row term, eq. 9) and the action gap ‖π(zˢ, o_t) − π(zᵗ, o_t)‖² (the deterministic means: what the
teacher would have done in the student's place), binned by the distance from the leading wheel's front to the next
riser of its lane. A gap that lives at the risers says the teacher's latent holds what the student's history lacks
there (docs/experiments.md#student-gap).

    python student_gap.py CKPT [--risers 0.12,0.16] [--tread 0.32] [--agents 32] [--out DIR]

prints one table a riser and, with --out, writes DIR/gap.json and DIR/gap.png.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from report import PROTOCOL, EvalError, grid_lanes

# m from the leading wheel's front to the next riser: bin edges (the last bin is open); negative while over it
BINS_M = (-0.15, -0.05, 0.0, 0.05, 0.1, 0.2, 0.3, 0.6)
BEHIND_M = 0.15          # a riser stays "next" until the wheel's front is this far past it


def riser_ahead(riser_x: np.ndarray, x_front: np.ndarray, behind: float = BEHIND_M) -> np.ndarray:
    """(N,) m from each robot's leading wheel front x_front to the first riser of its lane (riser_x, (N, K), inf
    where a lane has fewer) at x > x_front − behind; inf past the last one."""
    d = riser_x - np.asarray(x_front)[:, None]
    return np.where(d > -behind, d, np.inf).min(1)


class GapBins:
    """Sums of steps, ‖Δz‖² and ‖Δa‖² per distance bin (len(BINS_M) bins: below the first edge is dropped)."""

    def __init__(self):
        self.sums = np.zeros((len(BINS_M), 3))

    def add(self, dist: np.ndarray, dz2: np.ndarray, da2: np.ndarray) -> None:
        b = np.digitize(dist, BINS_M) - 1                 # -1: further past a riser than BINS_M[0]
        keep = b >= 0
        np.add.at(self.sums, b[keep], np.stack([np.ones(keep.sum()), dz2[keep], da2[keep]], 1))

    def rows(self) -> list:
        """[{lo_m, hi_m, steps, latent_gap, action_gap}] (means over the bin's robot-steps, None where empty)."""
        out = []
        for i, (n, z, a) in enumerate(self.sums):
            hi = BINS_M[i + 1] if i + 1 < len(BINS_M) else None
            out.append({"lo_m": BINS_M[i], "hi_m": hi, "steps": int(n),
                        "latent_gap": float(z / n) if n else None, "action_gap": float(a / n) if n else None})
        return out


def run_gap(agent, ckpt: dict, cfg_env: dict, riser: float, tread: float, agents: int, seed: int = 7) -> dict:
    """The student on one lane of box stairs: {riser, tread, success (%), bins: GapBins.rows()}."""
    import torch
    import evaluate
    from metrics import OUTCOME_SUCCESS
    bins = GapBins()

    def on_step(env, running):
        rows = np.flatnonzero(running)
        if not rows.size:
            return
        o = env.get_observations()
        with torch.no_grad():
            obs = torch.from_numpy(o["obs"][rows])
            obs_n, down = agent.obs_norm(obs), agent.standup_gate(obs)
            z_s = agent.student_latent(torch.from_numpy(o["obs_history"][rows]))
            z_t = agent.teacher_latent(torch.from_numpy(o["privileged"][rows]))
            da = agent.mean_action(z_s, obs_n, down) - agent.mean_action(z_t, obs_n, down)
        front = env.wheel_pos_w[rows, :, 0].max(1) + env.wheel_radius
        dist = riser_ahead(env.terrain.riser_x[env.terrain_type[rows]], front)
        bins.add(dist, ((z_s - z_t) ** 2).sum(1).numpy(), (da ** 2).sum(1).numpy())

    res = evaluate.run_stairs(agent, "student", ckpt, cfg_env, grid_lanes([riser], [tread]), agents,
                              PROTOCOL["command_vx_m_s"], seed, noise=True, on_step=on_step, privileged=True,
                              overrides=(f"env.sim.nthread={cfg_env['sim']['nthread']}",))
    return {"riser": riser, "tread": tread, "agents": agents,
            "success": 100.0 * float((res["outcome"] == OUTCOME_SUCCESS).mean()), "bins": bins.rows()}


def plot(cells: list, path: str, title: str) -> None:
    """The two gaps against the distance bins, one line a riser."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    labels = [f"{r['lo_m']:+.2f}" for r in cells[0]["bins"]]
    for cell in cells:
        for ax, key in zip(axes, ("latent_gap", "action_gap")):
            y = [np.nan if r[key] is None else r[key] for r in cell["bins"]]
            ax.plot(range(len(y)), y, "o-", label=f"{100 * cell['riser']:.0f} cm ({cell['success']:.0f} % climb)")
    for ax, name in zip(axes, ("‖zˢ − zᵗ‖²", "‖π(zˢ,o) − π(zᵗ,o)‖²")):
        ax.set_xticks(range(len(labels)), labels, rotation=45)
        ax.set_xlabel("next riser ahead of the wheel, from (m)")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    """CLI: the gap table of one checkpoint's deployed student."""
    import torch
    import checkpoint
    from config import ConfigError, check_output_dir, upgrade_config
    from evaluate import _riser_list
    p = argparse.ArgumentParser(description="Where the deployed student departs from its teacher on box stairs.")
    p.add_argument("checkpoint", metavar="CKPT")
    p.add_argument("--risers", type=_riser_list, default=[0.12, 0.16], help="m, comma-separated (default 0.12,0.16)")
    p.add_argument("--tread", type=float, default=0.32, help="m (default 0.32)")
    p.add_argument("--agents", type=int, default=32, help="robots a riser (default 32)")
    p.add_argument("--out", help="folder for gap.json and gap.png")
    a = p.parse_args(argv)
    try:
        if a.agents < 1:
            raise EvalError(f"--agents must be >= 1, got {a.agents}")
        if not 0.2 <= a.tread <= 0.6:
            raise EvalError(f"--tread must be in [0.2, 0.6] m, got {a.tread}")
        if a.out:
            check_output_dir(a.out, "--out")
        ckpt = checkpoint.read_checkpoint(a.checkpoint)
        agent = checkpoint.build_agent(ckpt).eval()
        if agent.student_encoder is None or agent.teacher_encoder is None:
            raise EvalError(f"method {agent.method!r} lacks a teacher or a student encoder: no gap to measure")
    except (OSError, ValueError, ConfigError, EvalError) as e:
        print(f"student_gap.py: error: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    cfg_env = upgrade_config(ckpt["config"])[0]["env"]
    cfg_env["sim"]["nthread"] = 1
    cells = [run_gap(agent, ckpt, cfg_env, r, a.tread, a.agents) for r in a.risers]
    for c in cells:
        print(f"{a.checkpoint} (iteration {ckpt['iteration']}): {100 * c['riser']:.0f} cm x {100 * a.tread:.0f} cm, "
              f"student climbs {c['success']:.1f} % of {a.agents}")
        print("  next riser ahead (m)   steps  latent gap  action gap")
        for r in c["bins"]:
            hi = "" if r["hi_m"] is None else f"{r['hi_m']:+.2f}"
            span = f"{r['lo_m']:+.2f} .. {hi}"
            if r["steps"]:
                print(f"  {span:>20} {r['steps']:7d}  {r['latent_gap']:10.3f}  {r['action_gap']:10.3f}")
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, "gap.json"), "w") as f:
            json.dump({"checkpoint": a.checkpoint, "iteration": int(ckpt["iteration"]), "cells": cells}, f, indent=1)
        plot(cells, os.path.join(a.out, "gap.png"), f"{a.checkpoint}, iteration {ckpt['iteration']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
