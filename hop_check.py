"""The reference-hop check (not in the paper): does the stairs_hop_ref aid's scripted hop climb box stairs at all?

evaluate.py's --reference-hop and --hop-mix. The stairs_hop_ref aid (env.rewards.hop_ref_*) and this check of it
are this implementation's, not the paper's. The checkpoint and scene helpers are evaluate.py's, imported inside the
functions (evaluate -> hop_check at module level, never the other way).
"""
from __future__ import annotations

import argparse
import itertools
import os

import numpy as np

from report import _lane, write_json


def run_reference_hop(agent, ckpt: dict, cfg_env: dict, risers: list, agents_per_lane: int, seed: int,
                      noise=False, overrides=(), tread=0.32, num_steps=6, command_vx=0.4, episode_s=14.0,
                      mixes=(1.0,), start_x=None, reference=None) -> dict:
    """Play the config's reference hop over the teacher on box stairs, one lane per riser: the teacher drives
    (wheels, abad) and the hips and knees follow env.hop_ref_actions near each riser. A check that the
    stairs_hop_ref aid rewards a motion that climbs at all; not a policy. With mixes other than 1 the robots
    execute the training's action mix (1 - β_mix)·a + β_mix·a_ref there instead (dynawm.DynaWM.collect), one
    group of agents_per_lane robots per (β_mix, riser): how much of the reference the policy still needs.
    Per robot, over its first episode: lane, β_mix, the highest tread reached with both wheels on it
    (0..num_steps), whether it fell (before its base came within 0.5 m of the top landing's end, where its
    trial ends), and on the step before the fall its projected gravity along the base x
    (> 0: pitched nose-down) and its speed up the stairs (world x, m/s, an exponential mean over the last
    ~0.5 s, so that the tip itself weighs little), and the highest both wheels' bottoms came at once while its
    trial ran (m). `reference` (env -> (N, 8), NaN: the teacher's) replaces env.hop_ref_actions (hop_probe.py's
    per-robot hops); `start_x` moves the spawn point along the run-up."""
    from evaluate import choose_policy, make_actor, make_env, scene_env_cfg
    lanes = [_lane(tread, h, num_steps) for h in risers]
    c = scene_env_cfg(cfg_env, lanes, command_vx, episode_s, noise=noise, overrides=overrides, start_x=start_x)
    n = len(lanes) * len(mixes) * agents_per_lane
    env = make_env(c, n, seed, ckpt)
    act = make_actor(agent, choose_policy(agent, "teacher"))
    reference = reference or (lambda e: e.hop_ref_actions())
    rw = env.cfg["rewards"]
    lane = env.terrain_type.copy()                       # robots alternate lanes (i % lanes), then mixes
    mix = np.asarray(mixes, dtype=float)[(np.arange(n) // len(lanes)) % len(mixes)]
    riser = np.asarray(risers, dtype=float)[lane]
    first_riser = np.broadcast_to(env.stairs_start_x, (n,))
    reached, fell, alive, lift = np.zeros(n, np.int64), np.zeros(n, bool), np.ones(n, bool), np.zeros(n)
    fall_gx, fall_vx, vx = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n)
    obs = env.reset()
    for _ in range(int(episode_s / env.dt) - 1):
        ref = reference(env)                             # NaN outside the zones: the teacher's action stays
        a = act(obs)
        a = np.where(np.isnan(ref), a, (1.0 - mix[:, None]) * a + mix[:, None] * ref).astype(np.float32)
        vx += (env.dt / 0.5) * (env.last_base_vel_w[:, 0] - vx)   # world velocity of the latest step
        gx = env.projected_gravity[:, 0].copy()          # taken before the step: a fallen robot is reset in it
        obs, _, done, info = env.step(a)
        falls = alive & done & ~info["time_outs"]
        fall_gx, fall_vx = np.where(falls, gx, fall_gx), np.where(falls, vx, fall_vx)
        fell |= falls
        alive &= ~done
        # past the top landing's end the trial is over: a robot driving on would drop off its edge (at 1.5-2.7x
        # the command, hopping robots got there within the 14 s), and that drop is not a fall on the stairs
        alive &= env.base_pos[:, 0] < env.stairs_end_x - 0.5
        # a tread k is reached when both wheels' bottoms stand at k risers (+-2 cm) past its riser
        h = env.wheel_pos_w[:, :, 2] - env.wheel_radius
        lift = np.where(alive, np.maximum(lift, h.min(1)), lift)
        k = np.clip(np.round(h / riser[:, None]).min(1), 0, num_steps).astype(np.int64)
        past = env.wheel_pos_w[:, :, 0].min(1) > first_riser + (k - 1) * tread
        level = (np.abs(h - (k * riser)[:, None]) < 0.02).all(1)
        reached = np.where(alive & past & level, np.maximum(reached, k), reached)
    return {"lane": lane, "mix": mix, "riser": riser, "treads": reached, "fell": fell, "fall_gx": fall_gx,
            "fall_vx": fall_vx, "lift": lift, "num_steps": num_steps, "tread": tread, "command_vx": command_vx,
            "zones": list(rw["hop_ref_zones"]), "knee": list(rw["hop_ref_knee"]), "lean": list(rw["hop_ref_lean"])}


def reference_hop_report(a, log) -> dict:
    """--reference-hop: run_reference_hop for the checkpoint, a table on stdout, reference_hop.json in --out."""
    from evaluate import _default_out, load_agent
    cfg, agent, ckpt = load_agent(a.checkpoint)
    risers = a.risers or [0.12]
    agents = a.agents_given or 16
    res = run_reference_hop(agent, ckpt, cfg["env"], risers, agents, a.seed, noise=a.noise, overrides=a.set,
                            mixes=a.hop_mix)
    rows = []
    for beta, (i, h) in itertools.product(a.hop_mix, enumerate(risers)):
        sel = (res["lane"] == i) & (res["mix"] == beta)
        t = res["treads"][sel]
        f = sel & res["fell"]
        rows.append({"hop_mix": beta, "riser_m": h, "robots": int(sel.sum()), "mean_treads": float(t.mean()),
                     "reached_first": float(np.mean(t >= 1)), "reached_top": float(np.mean(t == res["num_steps"])),
                     "fell": float(np.mean(res["fell"][sel])),
                     # of the robots that fell: nose-down (projected gravity x > 0.5) and speed, before the fall
                     "fell_nose_down": float(np.mean(res["fall_gx"][f] > 0.5)) if f.any() else None,
                     "fall_vx_m_s": float(np.mean(res["fall_vx"][f])) if f.any() else None})
    print(f"reference hop (zones {res['zones']} m, knee {res['knee']} rad, hip lean {res['lean']} rad) over the "
          f"teacher of {a.checkpoint}; {res['tread']} m treads, {res['num_steps']} steps, v_x {res['command_vx']} m/s, "
          f"noise {'on' if a.noise else 'off'}")
    print("| β_mix | riser (m) | robots | treads reached (mean) | reached the first | reached the top | fell | "
          "of those, nose-down | their speed (m/s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        down = "–" if r["fell_nose_down"] is None else f"{100 * r['fell_nose_down']:.0f} %"
        vx = "–" if r["fall_vx_m_s"] is None else f"{r['fall_vx_m_s']:.2f}"
        print(f"| {r['hop_mix']:g} | {r['riser_m']:.2f} | {r['robots']} | {r['mean_treads']:.2f} | "
              f"{100 * r['reached_first']:.0f} % | {100 * r['reached_top']:.0f} % | {100 * r['fell']:.0f} % | "
              f"{down} | {vx} |")
    out = a.out or _default_out(a.checkpoint)
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "reference_hop.json"), {"rows": rows, "zones": res["zones"], "knee": res["knee"],
                                                         "lean": res["lean"], "noise": bool(a.noise)})
    log(f"wrote {out}/reference_hop.json")
    return {"rows": rows}


def mix_list(text: str) -> list:
    """argparse type of --hop-mix: comma-separated, distinct action mix weights in [0, 1]."""
    try:
        mixes = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--hop-mix takes comma-separated weights, e.g. 0,0.5,1, got '{text}'")
    if min(mixes) < 0 or max(mixes) > 1 or len(set(mixes)) < len(mixes):
        raise argparse.ArgumentTypeError(f"--hop-mix: distinct weights in [0, 1], got '{text}'")
    return mixes
