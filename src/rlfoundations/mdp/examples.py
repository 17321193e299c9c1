"""Built-in MDPs: the lesson's exercise, Sutton and Barto's examples, Gymnasium toy text.

Every constructor builds P and R with array operations over all states at once (loops run
over actions only). ``from_gymnasium`` reads a Python dict table, the one input that must
be walked entry by entry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
import scipy.sparse as sp

from .model import TabularMDP

GRID_ACTIONS = ("north", "south", "east", "west")
_MOVES = np.array([[-1, 0], [1, 0], [0, 1], [0, -1]])  # (d_row, d_col) per GRID_ACTIONS


def three_state() -> TabularMDP:
    """A 3-state, 2-action MDP for exercise 1 (value iteration by hand), gamma = 0.9.

    States s0, s1, s2; actions a0 = "left", a1 = "right". P[a, s, s'] = P(s'|s,a):

        P[left]  = [[1.0, 0.0, 0.0],      P[right] = [[0.2, 0.8, 0.0],
                    [0.5, 0.5, 0.0],                  [0.0, 0.2, 0.8],
                    [0.0, 0.5, 0.5]]                  [0.0, 0.0, 1.0]]

    R(s,a), shape (S, A), rows s0, s1, s2, columns left, right:

        R = [[0.5, 0.0],
             [0.0, 0.0],
             [1.0, 2.0]]

    Value iteration from V_0 = 0, V_{k+1}(s) = max_a [R(s,a) + 0.9 sum_s' P(s'|s,a) V_k(s')]:

        V_1 = [0.5,    0.0,    2.0]                      (= max_a R(s,a))
        V_2 = [0.95,   1.44,   3.8]
              s0: left 0.5 + 0.9*0.5 = 0.95;  right 0.9*(0.2*0.5 + 0.8*0) = 0.09
              s1: left 0.9*(0.5*0.5) = 0.225; right 0.9*(0.8*2.0) = 1.44
              s2: left 1 + 0.9*(0.5*0 + 0.5*2) = 1.9; right 2 + 0.9*2 = 3.8
        V_3 = [1.3550, 2.9952, 5.42]
              s0: left 0.5 + 0.9*0.95 = 1.355;  right 0.9*(0.2*0.95 + 0.8*1.44) = 1.2078
              s1: left 0.9*(0.5*0.95 + 0.5*1.44) = 1.0755
                  right 0.9*(0.2*1.44 + 0.8*3.8) = 2.9952
              s2: left 1 + 0.9*(0.5*1.44 + 0.5*3.8) = 3.358;  right 2 + 0.9*3.8 = 5.42

    V* = [15.4194, 17.5610, 20.0] with the policy "right" everywhere (s2: 2/(1-0.9) = 20;
    s1: 0.9*0.8*20/(1-0.9*0.2) = 17.5610; s0: 0.9*0.8*17.5610/(1-0.9*0.2) = 15.4194).
    ``rlf mdp solve three-state --iterations 3 --show-trace`` prints V_1, V_2, V_3.
    """
    P = np.array([
        [[1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5]],
        [[0.2, 0.8, 0.0], [0.0, 0.2, 0.8], [0.0, 0.0, 1.0]],
    ])
    R = np.array([[0.5, 0.0], [0.0, 0.0], [1.0, 2.0]])
    return TabularMDP(P, R, 0.9, state_names=("s0", "s1", "s2"),
                      action_names=("left", "right"), name="three-state")


def _grid_moves(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """(next state, bumped) of shape (S, 4) for deterministic grid moves (row-major s)."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    nr = r[:, None] + _MOVES[None, :, 0]
    nc = c[:, None] + _MOVES[None, :, 1]
    bumped = (nr < 0) | (nr >= rows) | (nc < 0) | (nc >= cols)
    nxt = np.where(bumped, np.arange(rows * cols)[:, None], nr * cols + nc)
    return nxt, bumped


def _deterministic(nxt: np.ndarray) -> sp.csr_matrix:
    """CSR (S*A, S) with one 1 per row: row s*A + a -> nxt[s, a]."""
    n = nxt.size
    return sp.csr_matrix((np.ones(n), nxt.ravel(), np.arange(n + 1)), shape=(n, nxt.shape[0]))


def gridworld() -> TabularMDP:
    """Sutton and Barto Example 3.5: a 5x5 grid, gamma = 0.9, actions north/south/east/west.

    State s = 5*row + col. Every action in A = (0, 1) gives +10 and moves to A' = (4, 1);
    in B = (0, 3) it gives +5 and moves to B' = (2, 3). A move off the grid gives -1 and
    leaves the state unchanged; every other move gives 0. Under the equiprobable policy
    V(0,1) = 8.7893 (Fig. 3.2); V*(0,1) = 10 / (1 - 0.9^5) = 24.419 (Fig. 3.5).
    """
    rows = cols = 5
    nxt, bumped = _grid_moves(rows, cols)
    R = np.where(bumped, -1.0, 0.0)
    a_state, a_prime = 0 * cols + 1, 4 * cols + 1
    b_state, b_prime = 0 * cols + 3, 2 * cols + 3
    nxt[a_state], R[a_state] = a_prime, 10.0
    nxt[b_state], R[b_state] = b_prime, 5.0
    names = [f"({r},{c})" for r in range(rows) for c in range(cols)]
    return TabularMDP(_deterministic(nxt), R, 0.9, state_names=names,
                      action_names=GRID_ACTIONS, grid=(rows, cols), name="gridworld")


def small_gridworld() -> TabularMDP:
    """Sutton and Barto Example 4.1: a 4x4 grid, gamma = 1, reward -1 on every step.

    States 0..15 row-major; the corners 0 and 15 are terminal (value 0). Moves off the
    grid leave the state unchanged. Under the equiprobable policy the converged values are
    0 -14 -20 -22 / -14 -18 -20 -20 / -20 -20 -18 -14 / -22 -20 -14 0 (Fig. 4.1).
    """
    rows = cols = 4
    nxt, _ = _grid_moves(rows, cols)
    R = np.full((rows * cols, 4), -1.0)
    return TabularMDP(_deterministic(nxt), R, 1.0, terminal=[0, rows * cols - 1],
                      state_names=[str(s) for s in range(rows * cols)],
                      action_names=GRID_ACTIONS, grid=(rows, cols), name="small-gridworld")


def gamblers(p_heads: float = 0.4, goal: int = 100, gamma: float = 1.0) -> TabularMDP:
    """Sutton and Barto Example 4.3, the gambler's problem.

    States: capital s = 0..goal, with 0 and goal terminal. Actions: stakes a = 0..goal//2,
    available where a <= min(s, goal - s) (the ``action_mask``). The coin comes up heads
    with probability p_heads: s -> s + a, else s -> s - a. Reward +1 on reaching the goal,
    0 otherwise, so V*(s) is the probability of reaching the goal. For p_heads = 0.4:
    V*(25) = 0.16, V*(50) = 0.4, V*(75) = 0.64.
    """
    if not 0.0 < float(p_heads) < 1.0:
        raise ValueError(f"p_heads must be in (0, 1), got {p_heads!r}")
    if int(goal) != goal or goal < 2:
        raise ValueError(f"goal must be an integer >= 2, got {goal!r}")
    goal = int(goal)
    S, A = goal + 1, goal // 2 + 1
    s, a = np.meshgrid(np.arange(S), np.arange(A), indexing="ij")
    mask = a <= np.minimum(s, goal - s)
    live = mask & (s > 0) & (s < goal)
    row = (s * A + a)[live]
    win, lose = (s + a)[live], (s - a)[live]
    P = sp.csr_matrix(
        (np.concatenate([np.full(row.size, p_heads), np.full(row.size, 1.0 - p_heads)]),
         (np.concatenate([row, row]), np.concatenate([win, lose]))), shape=(S * A, S))
    R = np.where(live & (s + a == goal), p_heads, 0.0)
    return TabularMDP(P, R, gamma, terminal=[0, goal], action_mask=mask,
                      state_names=[str(x) for x in range(S)],
                      action_names=[f"stake {x}" for x in range(A)], name="gamblers")


def from_gymnasium(env: Any, gamma: float) -> TabularMDP:
    """A TabularMDP from a Gymnasium toy-text environment's table ``env.unwrapped.P``.

    ``env`` is an environment or its id (e.g. "FrozenLake-v1", "Taxi-v4",
    "CliffWalking-v1"). The table maps s -> a -> [(prob, s', reward, done), ...]. A
    transition flagged ``done`` ends the episode, so it must not bootstrap from the table
    of s': it is routed to one extra absorbing terminal state, index S (named "done"),
    with value 0. Rewards are R(s,a) = sum over entries of prob * reward. The initial
    distribution is the environment's ``initial_state_distrib`` (0 on "done").
    """
    if isinstance(env, str):
        import gymnasium as gym

        env = gym.make(env)
    u = getattr(env, "unwrapped", env)
    table = getattr(u, "P", None)
    if not isinstance(table, dict):
        raise TypeError(f"{type(u).__name__} has no toy-text transition table env.unwrapped.P "
                        "(a dict s -> a -> [(prob, next_state, reward, done), ...])")
    S = len(table)
    A = int(u.action_space.n)
    # The table is a Python dict: reading it entry by entry is the only way in (O(nnz)).
    entries = np.array([(s, a, p, s2, r, d) for s, acts in table.items()
                        for a, lst in acts.items() for (p, s2, r, d) in lst], dtype=np.float64)
    s, a, p, s2, r, done = entries.T
    s, a, s2 = s.astype(np.int64), a.astype(np.int64), s2.astype(np.int64)
    done = done.astype(bool)
    S1 = S + 1
    target = np.where(done, S, s2)
    rows = np.concatenate([s * A + a, S * A + np.arange(A)])
    cols = np.concatenate([target, np.full(A, S)])
    vals = np.concatenate([p, np.zeros(A)])
    P = sp.csr_matrix((vals, (rows, cols)), shape=(S1 * A, S1))
    R = np.bincount(s * A + a, weights=p * r, minlength=S1 * A).reshape(S1, A)
    init = getattr(u, "initial_state_distrib", None)
    initial = None
    if init is not None:
        initial = np.append(np.asarray(init, dtype=np.float64), 0.0)
    grid = None
    if hasattr(u, "nrow") and hasattr(u, "ncol"):
        grid = (int(u.nrow), int(u.ncol))
    elif getattr(u, "shape", None) is not None and len(u.shape) == 2:
        grid = (int(u.shape[0]), int(u.shape[1]))
    names = None
    if type(u).__name__ == "FrozenLakeEnv":  # label cells with their letter (S F H G)
        letters = np.asarray(u.desc).astype(str).ravel()
        names = [f"{i}:{c}" for i, c in enumerate(letters)] + ["done"]
    action_names = {
        "FrozenLakeEnv": ("west", "south", "east", "north"),
        "CliffWalkingEnv": ("north", "east", "south", "west"),
        "TaxiEnv": ("south", "north", "east", "west", "pickup", "dropoff"),
    }.get(type(u).__name__)
    spec = getattr(env, "spec", None)
    name = spec.id if spec is not None else type(u).__name__
    return TabularMDP(P, R, gamma, initial=initial, terminal=[S], grid=grid,
                      state_names=names, action_names=action_names, name=name)


@dataclass(frozen=True)
class Example:
    """A built-in MDP: how to build it, its size and a one-line description."""

    build: Callable[[], TabularMDP]
    states: int
    actions: int
    gamma: float
    description: str


def _gym(env_id: str, gamma: float, **kwargs) -> Callable[[], TabularMDP]:
    def build() -> TabularMDP:
        import gymnasium as gym

        return from_gymnasium(gym.make(env_id, **kwargs), gamma)

    return build


def _packaged(filename: str) -> Callable[[], TabularMDP]:
    def build() -> TabularMDP:
        from .io import load_json

        path = resources.files("rlfoundations.mdp") / "data" / filename
        with resources.as_file(path) as p:
            return load_json(p)

    return build


EXAMPLES: dict[str, Example] = {
    "three-state": Example(three_state, 3, 2, 0.9, "lesson exercise 1: VI by hand"),
    "gridworld": Example(gridworld, 25, 4, 0.9, "Sutton & Barto Ex. 3.5 (Fig. 3.2, 3.5)"),
    "small-gridworld": Example(small_gridworld, 16, 4, 1.0,
                               "Sutton & Barto Ex. 4.1, terminal corners"),
    "gamblers": Example(gamblers, 101, 51, 1.0, "Sutton & Barto Ex. 4.3, p_heads = 0.4"),
    "recycling-robot": Example(_packaged("recycling_robot.json"), 2, 3, 0.9,
                               "Sutton & Barto Ex. 3.3 (JSON file, action mask)"),
    "frozenlake": Example(_gym("FrozenLake-v1", 0.99), 17, 4, 0.99,
                          "FrozenLake-v1 4x4, slippery (+1 'done' state)"),
    "frozenlake8x8": Example(_gym("FrozenLake-v1", 0.99, map_name="8x8"), 65, 4, 0.99,
                             "FrozenLake-v1 8x8, slippery (+1 'done' state)"),
    "taxi": Example(_gym("Taxi-v4", 0.99), 501, 6, 0.99, "Taxi-v4 (+1 'done' state)"),
    "cliffwalking": Example(_gym("CliffWalking-v1", 0.99), 49, 4, 0.99,
                            "CliffWalking-v1 (+1 'done' state)"),
}


def make(name: str) -> TabularMDP:
    """Build the built-in MDP ``name`` (one of ``EXAMPLES``)."""
    key = name.lower().replace("_", "-")
    if key not in EXAMPLES:
        raise ValueError(f"unknown MDP {name!r}; built-in MDPs: {', '.join(EXAMPLES)}")
    return EXAMPLES[key].build()


def load_mdp(spec: str) -> TabularMDP:
    """A built-in MDP by name, or a JSON file (docs/mdp.md) by path."""
    from pathlib import Path

    from .io import load_json

    key = spec.lower().replace("_", "-")
    if key in EXAMPLES:
        return make(key)
    if spec.endswith(".json") or Path(spec).exists():
        return load_json(spec)
    raise ValueError(f"unknown MDP {spec!r}: not a built-in name ({', '.join(EXAMPLES)})"
                     " nor a JSON file")
