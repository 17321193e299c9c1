"""TD control: Q learned from samples, N independent runs stepped together.

Each algorithm moves one entry of Q toward a target after every step (alpha the step size,
(s, a, r, s') the transition; the target bootstraps only when s' is not terminal):

    Q(s,a) <- Q(s,a) + alpha [target - Q(s,a)]

    sarsa            target = r + gamma Q(s', a'),  a' ~ pi_behaviour(.|s')      (on-policy)
    q-learning       target = r + gamma max_a' Q(s', a')                        (off-policy)
    expected-sarsa   target = r + gamma sum_a' pi_behaviour(a'|s') Q(s', a')
    double-q         two tables; a coin picks which one learns:
                     Q1(s,a) <- ... r + gamma Q2(s', argmax_a' Q1(s', a'))      (and swapped)
    n-step-sarsa     target = sum_{i<n} gamma^i r_{t+i} + gamma^n Q(s_{t+n}, a_{t+n})
    soft-q           target = r + gamma V_soft(s'),
                     V_soft(s') = tau log sum_a' exp(Q(s', a') / tau)          (soft Bellman)

Behaviour policies are the lesson's (section 71.2): epsilon-greedy around argmax_a Q(s,a)
(ties broken at random), or softmax(Q(s,a) / tau), with a schedule over each run's
episodes. Step sizes are alpha (constant, or a schedule over episodes) times 1 / N(s,a)^omega
where omega is given, N(s,a) the run's count of updates of the table being updated (double-q:
each table its own count, about half the visits). Per-MDP presets (``td.presets``) give
the settings a caller leaves out.

Measured against the exact answer: the trace records, per run and episode, the online
return, ||Q - Q*||_inf over the available (s, a) (Q* from value iteration, or the soft Q* of
soft value iteration for soft-q), and every ``eval_every`` episodes the exact value of the
run's greedy policy at the start distribution, against V*'s (the regret that matters; for
soft-q too, the hard V*: its greedy policy is judged by the return it earns).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from rlfoundations.mdp.model import TabularMDP
from rlfoundations.td.exact import greedy_values, optimal_q, reachable, soft_max
from rlfoundations.td.sampling import Sampler
from rlfoundations.td.schedules import Schedule

ControlAlgo = Literal["sarsa", "q-learning", "expected-sarsa", "double-q", "n-step-sarsa",
                      "soft-q"]
CONTROL_ALGOS: tuple[str, ...] = get_args(ControlAlgo)


@dataclass
class ControlSettings:
    """Settings of a TD control experiment (N runs of one algorithm on one MDP)."""

    algo: ControlAlgo = "q-learning"
    episodes: int = 500
    """Episodes per run."""
    runs: int = 100
    """Independent runs, stepped together."""
    alpha: float | Schedule = 0.1
    """Step size (the constant one, or the scale of 1/N^omega); a schedule over episodes."""
    omega: float | None = None
    """None or 0: alpha alone; else alpha / N(s,a)^omega, N the run's visit count."""
    behaviour: Literal["epsilon-greedy", "softmax"] = "epsilon-greedy"
    epsilon: Schedule = field(default_factory=lambda: Schedule(0.1))
    temperature: Schedule = field(default_factory=lambda: Schedule(1.0))
    """Softmax temperature of the behaviour (and tau of soft-q)."""
    n: int = 1
    """Steps of n-step SARSA."""
    q_init: float = 0.0
    seed: int = 0
    eval_every: int = 0
    """Exact value of each run's greedy policy every this many episodes (0: at the end)."""
    max_episode_steps: int = 10_000
    reward_std: np.ndarray | None = None
    """Gaussian noise added to R(s,a), shape (S, A) (None: the model's rewards)."""

    def check(self) -> None:
        if self.algo not in CONTROL_ALGOS:
            raise ValueError(f"unknown TD control algorithm {self.algo!r}; choose one of "
                             f"{', '.join(CONTROL_ALGOS)}")
        for name in ("episodes", "runs", "n", "max_episode_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("epsilon", "temperature"):
            if not isinstance(getattr(self, name), Schedule):
                raise TypeError(f"{name} must be a Schedule (Schedule(0.1) for a constant), "
                                f"got {getattr(self, name)!r}")
        if isinstance(self.alpha, Schedule):
            ends = self.alpha(np.array([0, int(self.episodes) - 1]))
            if not (ends > 0).all():
                raise ValueError(f"alpha must be > 0 over the episodes, got {self.alpha}")
        elif not (np.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        if self.omega is not None and self.omega != 0 and not 0.5 < self.omega <= 1.0:
            raise ValueError(f"omega must be 0 (no 1/N(s,a) factor) or in (0.5, 1] (the "
                             f"step sizes must sum to infinity, their squares not), got "
                             f"{self.omega}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0, got {self.eval_every}")


@dataclass
class ControlResult:
    """What N runs learned, and how close to the exact answer they were along the way.

    Shapes: (runs, episodes) for ``returns``, ``lengths``, ``q_error``; (runs, evals) for
    ``greedy_value``, evaluated after the episodes in ``eval_episodes``; (runs, S, A) for Q.
    ``Q_star`` is what ``q_error`` is measured against (soft-q: the soft Q* of its tau);
    ``V_star_start`` is always the (hard) V* at the start, which the greedy policy's exact
    value is compared with.
    """

    Q: np.ndarray
    Q_star: np.ndarray
    V_star_start: float
    returns: np.ndarray
    lengths: np.ndarray
    q_error: np.ndarray
    eval_episodes: np.ndarray
    greedy_value: np.ndarray
    start_action_counts: np.ndarray | None = None
    settings: ControlSettings | None = None

    @property
    def regret(self) -> np.ndarray:
        """V*(start) - V^greedy(start), (runs, evals); 0: the greedy policy is optimal."""
        return self.V_star_start - self.greedy_value


def greedy(q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """argmax_a q[r, a] of each row (R, A), a maximizer drawn at random where several tie
    (random numbers drawn only for those rows)."""
    a = q.argmax(1)
    best = q == q[np.arange(len(q)), a][:, None]
    ties = np.flatnonzero(best.sum(1) > 1)
    if len(ties):
        a[ties] = (rng.random((len(ties), q.shape[1])) * best[ties]).argmax(1)
    return a


class _Behaviour:
    """The behaviour policy's choices and probabilities for a batch of runs."""

    def __init__(self, s: ControlSettings, mdp: TabularMDP, rng: np.random.Generator):
        self.s, self.rng = s, rng

    def probs(self, q: np.ndarray, avail: np.ndarray, k: np.ndarray) -> np.ndarray:
        """pi(a|s) for rows q (R, A) at episode indices k (R,)."""
        if self.s.behaviour == "softmax":
            tau = self.s.temperature(k)[:, None]
            z = np.where(avail, (q - np.where(avail, q, -np.inf).max(1, keepdims=True)) / tau,
                         -np.inf)
            e = np.exp(z)
            return e / e.sum(1, keepdims=True)
        eps = self.s.epsilon(k)[:, None]
        qm = np.where(avail, q, -np.inf)
        best = qm == qm.max(1, keepdims=True)
        return ((1 - eps) * best / best.sum(1, keepdims=True)
                + eps * avail / avail.sum(1, keepdims=True))

    def act(self, q: np.ndarray, avail: np.ndarray, k: np.ndarray) -> np.ndarray:
        """a ~ pi(.|s) for rows q (R, A); unavailable actions hold -inf in q."""
        if self.s.behaviour == "softmax":
            cdf = np.cumsum(self.probs(q, avail, k), axis=1)
            u = self.rng.random(len(q))[:, None] * cdf[:, -1:]
            return np.minimum((cdf <= u).sum(1), q.shape[1] - 1)
        # epsilon-greedy, drawing only what is needed: argmax, a random maximizer where
        # several tie, a random available action where the run explores
        a = greedy(q, self.rng)
        explore = np.flatnonzero(self.rng.random(len(q)) < self.s.epsilon(k))
        if len(explore):
            a[explore] = (self.rng.random((len(explore), q.shape[1]))
                          * avail[explore]).argmax(1)
        return a


def learn_q(mdp: TabularMDP, settings: ControlSettings | None = None,
            preset: str | None = None, **overrides) -> ControlResult:
    """Run ``settings.runs`` independent runs of ``settings.algo`` on ``mdp`` for
    ``settings.episodes`` episodes each; every figure measured against Q* and V*.

    Without ``settings``, the built-in preset for ``mdp`` and the algorithm (if it has one,
    ``rlfoundations/presets/td.json``) fills every setting not in ``overrides``; ``preset``
    "none" uses the defaults of ``ControlSettings`` instead, a built-in MDP name or a JSON
    file of settings picks that preset (then also over ``settings``)."""
    from rlfoundations.td.presets import preset_for

    if settings is None or preset is not None:
        base = settings or ControlSettings()
        algo = overrides.get("algo", base.algo)
        values = preset_for(mdp, algo, preset)
        s = ControlSettings(**{**base.__dict__, **values, **overrides})
    else:
        s = ControlSettings(**{**settings.__dict__, **overrides}) if overrides else settings
    s.check()
    return _Control(mdp, s).run()


class _Control:
    def __init__(self, mdp: TabularMDP, s: ControlSettings):
        self.mdp, self.s = mdp, s
        self.rng = np.random.default_rng(s.seed)
        self.sampler = Sampler(mdp, s.runs, self.rng, s.max_episode_steps, s.reward_std)
        self.behaviour = _Behaviour(s, mdp, self.rng)
        N, S, A = s.runs, mdp.S, mdp.A
        tau = float(s.temperature.start) if s.algo == "soft-q" else None
        self.Q_star, self.V_star_start = optimal_q(mdp, tau)
        if tau is not None:  # the greedy policy's value is a hard value: against V*
            self.V_star_start = optimal_q(mdp)[1]
        init = np.where(mdp.q_mask, s.q_init, -np.inf)
        init[self.sampler.ends] = np.where(mdp.q_mask[self.sampler.ends], 0.0, -np.inf)
        self.Q = np.broadcast_to(init, (N, S, A)).copy()
        self.Q2 = self.Q.copy() if s.algo == "double-q" else None
        self.visits = np.zeros((N, S, A), dtype=np.int64) if s.omega else None
        """N(s,a) of alpha / N(s,a)^omega: the updates of Q(s,a) so far (of Q1 for double-q)."""
        self.visits2 = np.zeros_like(self.visits) if self.visits is not None and \
            self.Q2 is not None else None
        """double-q: the updates of Q2(s,a), Q2's own count."""
        self.runs = np.arange(N)
        self.episode = np.zeros(N, dtype=np.int64)
        self.G = np.zeros(N)
        E = s.episodes
        self.returns = np.full((N, E), np.nan)
        self.lengths = np.zeros((N, E), dtype=np.int64)
        self.q_error = np.full((N, E), np.nan)
        every = s.eval_every or E
        self.eval_at = np.unique(np.append(np.arange(every, E + 1, every), E))
        self.greedy_value = np.full((N, len(self.eval_at)), np.nan)
        self.is_eval = np.zeros(E + 1, dtype=bool)
        self.is_eval[self.eval_at] = True
        start = mdp.initial * ~self.sampler.ends
        self.start = start / start.sum()
        self.start_actions = np.zeros((N, E, A), dtype=np.int64)
        self._is_start = self.start > 0
        self.measured = mdp.q_mask & reachable(mdp, self._is_start)[:, None]
        """Where ||Q - Q*|| is measured: the available actions of the states that some
        policy reaches from the start (the others are never sampled)."""

    # ---------------------------------------------------------------- the loop
    def run(self) -> ControlResult:
        s, sampler = self.s, self.sampler
        if s.algo == "n-step-sarsa":
            self._run_n_step()
        else:
            a = self._act(self.runs, sampler.state)
            while (self.episode < s.episodes).any():
                a = self._step(a)
        return ControlResult(self.Q, self.Q_star, self.V_star_start, self.returns,
                             self.lengths, self.q_error, self.eval_at, self.greedy_value,
                             self.start_actions, s)

    def _table(self) -> np.ndarray:
        return self.Q if self.Q2 is None else self.Q + self.Q2

    def _act(self, runs: np.ndarray, states: np.ndarray) -> np.ndarray:
        q = self._table()[runs, states]
        return self.behaviour.act(q, self.mdp.q_mask[states], self.episode[runs])

    def _step(self, a: np.ndarray) -> np.ndarray:
        s, mdp, sampler, n = self.s, self.mdp, self.sampler, self.runs
        state = sampler.state.copy()
        live = self.episode < s.episodes
        self._count_start(a, live)
        nxt, r, terminated, truncated = sampler.step(a)
        a_next = self._act(n, nxt)
        gamma = mdp.gamma
        cont = gamma * ~terminated
        if s.algo == "double-q":
            self._double_q(state, a, r, nxt, cont, live)
        else:
            if s.algo == "sarsa":
                boot = self.Q[n, nxt, a_next]
            elif s.algo == "q-learning":
                boot = self.Q[n, nxt].max(1)
            elif s.algo == "expected-sarsa":
                q2 = self.Q[n, nxt]
                pi = self.behaviour.probs(q2, mdp.q_mask[nxt], self.episode)
                boot = (pi * np.where(np.isfinite(q2), q2, 0.0)).sum(1)
            else:  # soft-q
                boot = soft_max(self.Q[n, nxt], float(s.temperature.start))
            target = r + np.where(cont > 0, cont * boot, 0.0)
            self._move(self.Q, state, a, target, live)
        self.G += r
        done = terminated | truncated
        self._end_episodes(done, live)
        if done.any():  # a new episode: its first action is chosen in its start state
            a_next[done] = self._act(n[done], sampler.state[done])
        return a_next

    def _double_q(self, state, a, r, nxt, cont, live) -> None:
        assert self.Q2 is not None
        n = self.runs
        first = self.rng.random(len(n)) < 0.5
        tables = ((self.Q, self.Q2, first, self.visits), (self.Q2, self.Q, ~first, self.visits2))
        for learner, other, which, visits in tables:
            pick = greedy(learner[n, nxt], self.rng)
            target = r + np.where(cont > 0, cont * other[n, nxt, pick], 0.0)
            self._move(learner, state, a, target, live & which, visits)

    def _move(self, Q: np.ndarray, state, a, target, live,
              visits: np.ndarray | None = None) -> None:
        """Q(s,a) += alpha_t / N(s,a)^omega (target - Q(s,a)) in the live runs, N(s,a) counted
        in ``visits`` (the table's own count; default ``self.visits``)."""
        n = self.runs[live]
        st, at = state[live], a[live]
        sched = self.s.alpha
        alpha: float | np.ndarray = sched(self.episode[n]) if isinstance(sched, Schedule) \
            else sched
        visits = self.visits if visits is None else visits
        if visits is not None:
            visits[n, st, at] += 1
            alpha = alpha / visits[n, st, at] ** self.s.omega
        Q[n, st, at] += alpha * (target[live] - Q[n, st, at])

    def _count_start(self, a, live) -> None:
        """The first action of each live run's episode, by episode (``start_action_counts``)."""
        runs = np.flatnonzero((self.sampler.steps == 0) & live)
        self.start_actions[runs, self.episode[runs], a[runs]] += 1

    def _end_episodes(self, done: np.ndarray, live: np.ndarray) -> None:
        ended = done & live
        if ended.any():
            runs = self.runs[ended]
            k = self.episode[runs]
            self.returns[runs, k] = self.G[runs]
            self.lengths[runs, k] = self.sampler.steps[runs]
            table = self._table()[runs] / (2 if self.Q2 is not None else 1)
            with np.errstate(invalid="ignore"):  # -inf - -inf where no action is: masked
                diff = np.where(self.measured, np.abs(table - self.Q_star), 0.0)
            self.q_error[runs, k] = diff.reshape(len(runs), -1).max(1)
            self.episode[runs] += 1
            self._evaluate(runs)
        self.G[done] = 0.0
        self.sampler.reset(done)

    def _evaluate(self, runs: np.ndarray) -> None:
        """The exact value of the greedy policy of the runs that just reached an evaluation
        episode count."""
        k = self.episode[runs]
        hit = self.is_eval[k]
        if hit.any():
            r = runs[hit]
            col = np.searchsorted(self.eval_at, k[hit])
            q = self._table()[r]
            V = greedy_values(self.mdp, q.argmax(2))
            starts = self._is_start
            self.greedy_value[r, col] = V[:, starts] @ self.start[starts]

    # ------------------------------------------------------------- n-step SARSA
    def _run_n_step(self) -> None:
        """n-step SARSA (Sutton and Barto, sec. 7.2), per run: the last n + 1 states,
        actions and rewards in a ring; at time t the pair of time tau = t - n + 1 learns
        G = sum_{i=tau+1}^{min(tau+n, T)} gamma^(i-tau-1) r_i (+ gamma^n Q(s_{tau+n},
        a_{tau+n}) if tau + n < T), and at an episode's end the pairs still waiting."""
        s, mdp, sampler, n_runs = self.s, self.mdp, self.sampler, self.runs
        n, L = s.n, s.n + 1
        N = len(n_runs)
        S_buf = np.zeros((N, L), dtype=np.int64)
        A_buf = np.zeros((N, L), dtype=np.int64)
        R_buf = np.zeros((N, L))
        powers = mdp.gamma ** np.arange(n + 1)
        S_buf[:, 0] = sampler.state
        A_buf[:, 0] = self._act(n_runs, sampler.state)
        while (self.episode < s.episodes).any():
            live = self.episode < s.episodes
            t = sampler.steps.copy()  # this step's time index within each run's episode
            a = A_buf[n_runs, t % L]
            self._count_start(a, live)
            nxt, r, terminated, truncated = sampler.step(a)
            R_buf[n_runs, (t + 1) % L] = r
            S_buf[n_runs, (t + 1) % L] = nxt
            A_buf[n_runs, (t + 1) % L] = self._act(n_runs, nxt)
            self.G += r
            tau = t - n + 1
            done = terminated | truncated
            # at a step that does not end the episode, the pair of time tau learns
            self._n_step_update(S_buf, A_buf, R_buf, tau, t + 1, live & (tau >= 0) & ~done,
                                powers, np.ones(N, dtype=bool))
            if (done & live).any():  # T = t + 1: the pairs of times T-n ... T-1, in order,
                T = t + 1            # bootstrapping from Q(s_T, a_T) only if the episode was cut
                for j in range(n):
                    tau = T - n + j
                    self._n_step_update(S_buf, A_buf, R_buf, tau, T, done & live & (tau >= 0),
                                        powers, truncated)
            self._end_episodes(done, live)
            S_buf[done, 0] = sampler.state[done]
            A_buf[done, 0] = self._act(n_runs[done], sampler.state[done])

    def _n_step_update(self, S_buf, A_buf, R_buf, tau, now, which, powers,
                       bootstrap) -> None:
        """Q(s_tau, a_tau) toward G_{tau:end} = sum_{i=tau+1}^{end} gamma^(i-tau-1) r_i
        (+ gamma^(end-tau) Q(s_end, a_end) where ``bootstrap``), end = min(tau + n, now),
        in the runs where ``which``."""
        if not which.any():
            return
        n, L = self.s.n, self.s.n + 1
        runs = self.runs[which]
        tw = tau[which]
        end = np.minimum(tw + n, now[which])
        G = np.zeros(len(runs))
        for i in range(1, n + 1):
            G += np.where(tw + i <= end, powers[i - 1] * R_buf[runs, (tw + i) % L], 0.0)
        boot = self.Q[runs, S_buf[runs, end % L], A_buf[runs, end % L]]
        G += np.where(bootstrap[which] & np.isfinite(boot), powers[end - tw] * boot, 0.0)
        target = np.zeros(len(self.runs))
        state = np.zeros(len(self.runs), dtype=np.int64)
        act = np.zeros(len(self.runs), dtype=np.int64)
        target[which], state[which], act[which] = G, S_buf[runs, tw % L], A_buf[runs, tw % L]
        self._move(self.Q, state, act, target, which)
