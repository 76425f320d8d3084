"""Not in the paper: a reference stand-up per lying state, played under an action mix (algorithm.standup_mix).

RL from a walking policy did not find how to get up (docs/experiments.md#getting-up): its per-step Gaussian noise,
filtered by the PD law, never holds the coordinated targets for the second a stand-up needs. standup_probe.py finds,
per lying state, an open-loop motion of K keyframes (actions in the policy's units, each held to its end step) that
gets the base upright from many starts; `python standup_probe.py --save standup_refs.json` writes them. During
training, a robot whose episode started lying (env.start_state) executes (1 - β)·a + β·a_ref while its motion
plays: from its episode's first step until it has been upright (env.stood_up) or the probe's horizon (the stand-up
test's 5 s; the last keyframe is held to it, as in the probe). The buffer keeps the policy's own a_t (the mix is part
of the environment for PPO, as the reference hop's, stair_aids.HopAids), and β anneals to 0 (stair_aids.HopMixAnneal
with key "standup_mix"), so that the policy takes the motion over; algorithm.standup_bc_coef adds an imitation term
to the PPO step (HopAids.standup_term). The deployed policy never sees a reference.
"""
from __future__ import annotations

import json
import os

import numpy as np

from config import ConfigError


class StandupReference:
    """The motions of a standup_probe.py --save file, for the lying states `states` (env.init.fallen_states); `key`
    names the config key of the file in errors."""

    def __init__(self, path: str, states: list, blend_steps: int = 0, key: str = "algorithm.standup_ref"):
        full = os.path.join(os.path.dirname(os.path.abspath(__file__)), path)    # relative: to this folder
        if not os.path.isfile(full):
            raise ConfigError(f"{key}={path!r}: no such file (python standup_probe.py --save {path})")
        with open(full) as f:
            motions = json.load(f)["states"]
        missing = [s for s in states if s not in motions]
        if missing:
            raise ConfigError(f"{key}={path!r} has no motion for {', '.join(missing)} "
                              f"(env.init.fallen_states)")
        # per state index (one --save file: every motion has the same K keyframes): actions (S, K, 8), end steps (S, K)
        self.actions = np.array([motions[s]["actions"] for s in states], np.float64)
        self.end_steps = np.array([motions[s]["end_steps"] for s in states], np.int64)
        self.k = self.end_steps.shape[1]
        self.blend = int(blend_steps)     # policy steps over which a keyframe is reached from the one before
        self.horizon = np.array([motions[s]["horizon_steps"] for s in states], np.int64)

    def actions_for(self, start_state: np.ndarray, episode_step: np.ndarray, stood_up: np.ndarray) -> np.ndarray:
        """(N, 8) reference actions of robots whose episode started in fallen state `start_state` (-1: upright)
        at `episode_step` (policy steps since the reset), NaN where none plays: upright starts, robots that have been
        upright this episode, and from the horizon on. With blend_steps > 0 each keyframe is reached linearly over
        that many steps from the one before (not the probe's motion: a target the robot's state can follow)."""
        lying = start_state >= 0
        s = np.where(lying, start_state, 0)
        ends = self.end_steps[s]                                               # (N, K)
        frame = np.minimum((episode_step[:, None] >= ends).sum(1), self.k - 1)   # the keyframe playing
        on = lying & ~stood_up & (episode_step < self.horizon[s])
        out = self.actions[s, frame]
        if self.blend:      # linear from the keyframe before (the default pose, 0, before the first)
            before = np.where(frame[:, None] > 0, self.actions[s, np.maximum(frame - 1, 0)], 0.0)
            since = episode_step - np.where(frame > 0, ends[np.arange(len(s)), np.maximum(frame - 1, 0)], 0)
            w = np.minimum(since / self.blend, 1.0)[:, None]
            out = before + w * (out - before)
        out[~on] = np.nan
        return out
