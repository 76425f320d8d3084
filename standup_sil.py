"""Not in the paper: self-imitation of the stand-ups that exploration found (algorithm.standup_sil_coef > 0).

A robot that was down and got upright did it with the actions it sampled, in states of its own. The memory keeps
those (input, action) rows and the PPO step pulls the actor's mean toward them: filtered behaviour cloning, as in
self-imitation learning (Oh et al., 2018) with "the return beat the value" replaced by "the robot got upright".
Why it is needed: the exploration that finds stand-ups samples a robot that is down with σ·k (standup_std_scale),
and PPO's pull on a row's mean, (a − μ)/σ_row², is then k times weaker for a typical sample than on an upright row
(the deviation k times larger, 1/σ_row² k² times smaller); with k = 8 the mean hardly followed the stand-ups that
the samples found (docs/experiments.md#standup-sil).

A segment is a robot's steps from its first step down (HopAids.lying_down) until it is upright again, the last
`window` of them kept; then its rows go into a first-in first-out memory of `capacity` rows. A new episode drops the
segment, and so does a stand-up that took more than `max_len` steps from the first step down (0 = none is too slow):
algorithm.standup_sil_max_s keeps the fast stand-ups alone, where a slow one may have rocked through several
attempts whose actions an MSE averages (docs/choices.md#standup-sil). With `fastest` < 1 a segment is kept only if
its duration is within that share of the last `RECENT` stand-ups of its kind (stair_aids.lying_kind at its first
step down): the fastest of each lying state, so that the one state whose stand-ups are quickest does not fill the
memory alone (algorithm.standup_sil_fastest). The steps before the fall are not in it: on the stairs a crouching
climber is not upright (its base is low), and a segment from the last upright step held the failed hop that ended in
the fall (docs/experiments.md#standup-lanes). The memory is not saved in a checkpoint: a resumed run starts with an
empty one (docs/choices.md#standup-sil).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

RECENT = 256        # stand-ups of each kind whose durations set its fastest share's limit


class StandupMemory:
    """The rollout-side bookkeeping and the memory of upright-ending segments; `observe` once a control step (from
    HopAids.execute), `sample` in the PPO step."""

    def __init__(self, num_envs: int, window: int, capacity: int, is_student: torch.Tensor, max_len: int = 0,
                 fastest: float = 1.0):
        self.N, self.window, self.capacity, self.max_len, self.fastest = num_envs, window, capacity, max_len, fastest
        self.kind = np.zeros(num_envs, np.int64)            # how the robot lay at its segment's first step down
        self.recent = {}                                    # kind -> durations of its last RECENT stand-ups
        self.is_student = is_student.cpu()
        self.ring = None                                    # {field: (N, window, ...)}, allocated at the first row
        self.length = np.zeros(num_envs, np.int64)          # rows written into the segment (may exceed window)
        self.was_down = np.zeros(num_envs, bool)
        self.memory, self.size, self.head = None, 0, 0      # {field: (capacity, ...)}, FIFO
        self.segments, self.too_slow = 0, 0                 # segments stored, and dropped as too slow, so far

    def observe(self, upright: np.ndarray, new_episode: np.ndarray, down: np.ndarray, rows: dict,
                kind: np.ndarray | None = None) -> None:
        """One control step. upright, new_episode, down: (N,) of the state the action is taken in (a new episode:
        the robot was reset since the last step; down: env.down); rows: {field: (N, ...)} the inputs and the sampled
        action of this step (None: a variant without that input); kind: (N,) how each robot lies (None: one kind).
        First closes the segments that reached upright (stored where one held a step down) and drops those of new
        episodes; then writes this step's row for every robot that has been down since it was last upright."""
        rows = {k: v.detach().cpu() for k, v in rows.items() if v is not None}
        if self.ring is None:
            self.ring = {k: v.new_zeros(self.N, self.window, *v.shape[1:]) for k, v in rows.items()}
            self.memory = {k: v.new_zeros(self.capacity, *v.shape[1:]) for k, v in rows.items()}
            self.memory["is_student"] = torch.zeros(self.capacity, dtype=torch.bool)
        for i in np.flatnonzero(upright & self.was_down & (self.length > 0) & ~new_episode):
            self._store(i)
        end = upright | new_episode
        self.length[end], self.was_down[end] = 0, False
        starts = down & ~upright & ~self.was_down
        if kind is not None:
            self.kind[starts] = kind[starts]
        self.was_down |= starts
        write = np.flatnonzero(self.was_down)
        slot = torch.from_numpy(self.length[write] % self.window)
        for k, v in rows.items():
            self.ring[k][torch.from_numpy(write), slot] = v[write]
        self.length[write] += 1

    def _store(self, i: int) -> None:
        over_limit = bool(self.max_len) and self.length[i] > self.max_len
        if over_limit or not self._among_fastest(i):     # a segment over max_len does not enter its kind's record
            self.too_slow += 1
            return
        n = int(min(self.length[i], self.window))
        order = (np.arange(self.length[i] - n, self.length[i]) % self.window)      # oldest first
        if n > self.capacity:
            order, n = order[-self.capacity:], self.capacity
        at = (self.head + np.arange(n)) % self.capacity
        for k, ring in self.ring.items():
            self.memory[k][at] = ring[i, order]
        self.memory["is_student"][at] = bool(self.is_student[i])
        self.head, self.size = int((self.head + n) % self.capacity), min(self.capacity, self.size + n)
        self.segments += 1

    def _among_fastest(self, i: int) -> bool:
        """Robot i's stand-up is within the fastest share of the last RECENT of its kind (itself counted)."""
        if self.fastest >= 1:
            return True
        recent = self.recent.setdefault(int(self.kind[i]), deque(maxlen=RECENT))
        recent.append(int(self.length[i]))
        return self.length[i] <= np.quantile(np.fromiter(recent, float), self.fastest)

    def sample(self, n: int, device) -> dict | None:
        """n rows drawn uniformly from the memory (with replacement), on `device`; None while it is empty."""
        if self.size == 0:
            return None
        idx = torch.randint(self.size, (n,))
        return {k: v[idx].to(device) for k, v in self.memory.items()}
