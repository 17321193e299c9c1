"""N independent copies of a TabularMDP, stepped together as numpy arrays.

The learners of this package never see P or R: they see what an agent would, a state, an
action, a reward and the next state. ``Sampler`` draws them from the model, for N runs at
once, with one vectorized draw per step:

    s' ~ P(.|s, a)      one uniform u per run, located in the cumulative row of P
    r  = R(s, a)        the model's expected reward (plus Gaussian noise of std
                        ``reward_std(s, a)`` where given, for problems whose rewards are
                        random, such as the maximization-bias example)

An episode ends (``terminated``) when s' is a terminal state of the model, an absorbing
state (a state every action keeps in place with reward 0: its value is 0), or when the
row's missing mass is drawn (``missing_mass="terminates"`` MDPs). It is cut
(``truncated``) after ``max_episode_steps`` steps; a cut episode bootstraps from V(s'),
a terminated one does not.
"""

from __future__ import annotations

import numpy as np

from rlfoundations.mdp.model import ROW_SUM_TOL, TabularMDP


def check_learnable(mdp: TabularMDP, reward_std: np.ndarray | None = None) -> None:
    """Refuse, in one line, an MDP that no sampled learner can run on: no start state, a
    reward that is not finite, a non-terminal state with no action."""
    if not isinstance(mdp, TabularMDP):
        raise TypeError(f"expected a TabularMDP, got {type(mdp).__name__}")
    if not np.isfinite(mdp.R[mdp.action_mask]).all():
        s, a = np.argwhere(~np.isfinite(mdp.R) & mdp.action_mask)[0]
        raise ValueError(f"{mdp.name}: reward R({mdp.state_label(s)}, {mdp.action_label(a)}) "
                         f"is {mdp.R[s, a]}: sampled learning needs finite rewards")
    ends = mdp.terminal | mdp.absorbing
    if not (mdp.initial[~ends] > 0).any():
        raise ValueError(f"{mdp.name}: no start state: the initial distribution puts no mass "
                         "on a non-terminal state, so no episode can begin")
    stuck = ~ends & ~mdp.action_mask.any(axis=1)
    if stuck.any():
        raise ValueError(f"{mdp.name}: {mdp.state_label(np.flatnonzero(stuck)[0])} is not "
                         "terminal and has no available action")
    if reward_std is not None:
        std = np.asarray(reward_std, dtype=np.float64)
        if std.shape != mdp.R.shape or not np.isfinite(std).all() or (std < 0).any():
            raise ValueError(f"reward_std must be a finite, non-negative (S, A) = "
                             f"{mdp.R.shape} array")


class Sampler:
    """``runs`` copies of ``mdp``, each in its own episode, stepped together.

    ``state`` (runs,) is each run's current state; ``steps`` (runs,) the steps taken in its
    current episode. ``step(actions)`` returns (s', r, terminated, truncated), all (runs,),
    and leaves ``state`` at s' (call ``reset(mask)`` for the runs whose episode ended).
    """

    def __init__(self, mdp: TabularMDP, runs: int, rng: np.random.Generator,
                 max_episode_steps: int = 10_000, reward_std: np.ndarray | None = None):
        check_learnable(mdp, reward_std)
        if runs < 1:
            raise ValueError(f"runs must be >= 1, got {runs}")
        self.mdp, self.runs, self.rng = mdp, int(runs), rng
        self.max_episode_steps = int(max_episode_steps)
        self.reward_std = None if reward_std is None else np.asarray(reward_std, np.float64)
        P = mdp.P
        self._indptr, self._indices = P.indptr, P.indices
        rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
        within = np.cumsum(P.data) - np.repeat(
            np.concatenate([[0.0], np.cumsum(P.data)])[P.indptr[:-1]], np.diff(P.indptr))
        sums = np.zeros(P.shape[0])
        np.add.at(sums, rows, P.data)
        full = np.abs(sums - 1.0) <= ROW_SUM_TOL  # round-off: such a row never leaks
        within = np.where(full[rows], within / np.where(full, sums, 1.0)[rows], within)
        last = P.indptr[1:][full & (np.diff(P.indptr) > 0)] - 1
        within[last] = 1.0  # a full row ends at exactly 1: no draw falls past it
        # every row's cumulative probabilities, offset by the row index: one sorted array, so
        # a draw for row k is a search of k + u in it
        self._cum = rows + within
        # every row one next state with probability 1 (a deterministic MDP): no search
        self._deterministic = bool((np.diff(P.indptr) == 1).all() and full.all())
        self.ends = mdp.terminal | mdp.absorbing
        start = np.where(self.ends, 0.0, mdp.initial)
        self._start_cdf = np.cumsum(start / start.sum())
        self.state = np.zeros(self.runs, dtype=np.int64)
        self.steps = np.zeros(self.runs, dtype=np.int64)
        self.reset(np.ones(self.runs, dtype=bool))

    def reset(self, mask: np.ndarray) -> None:
        """Start a new episode in the runs where ``mask`` (runs,) is True."""
        k = int(mask.sum())
        if k:
            u = self.rng.random(k)
            s0 = np.searchsorted(self._start_cdf, u, side="right")
            self.state[mask] = np.minimum(s0, self.mdp.S - 1)
            self.steps[mask] = 0

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                 np.ndarray]:
        """One step of every run: s' ~ P(.|s,a), r = R(s,a); (s', r, terminated,
        truncated)."""
        s = self.state
        mdp = self.mdp
        row = s * mdp.A + actions
        if self._deterministic:
            return self._finish(s, actions, self._indices[row].astype(np.int64),
                                np.zeros(self.runs, dtype=bool))
        # u < 1 - 1e-9: row + u must stay below row + 1 in floating point for S*A < 4e6
        u = np.minimum(self.rng.random(self.runs), 1.0 - 1e-9)
        idx = np.searchsorted(self._cum, row + u, side="right")
        leaked = idx >= self._indptr[row + 1]  # the row's missing mass: the episode ends
        nxt = self._indices[np.minimum(idx, len(self._indices) - 1)].astype(np.int64)
        nxt = np.where(leaked, s, nxt)
        return self._finish(s, actions, nxt, leaked)

    def _finish(self, s: np.ndarray, actions: np.ndarray, nxt: np.ndarray,
                leaked: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        mdp = self.mdp
        reward = mdp.R[s, actions]
        if self.reward_std is not None:
            reward = reward + self.reward_std[s, actions] * self.rng.standard_normal(self.runs)
        terminated = leaked | self.ends[nxt]
        self.steps += 1
        truncated = ~terminated & (self.steps >= self.max_episode_steps)
        self.state = nxt
        return nxt, reward, terminated, truncated
