"""REINFORCE on CartPole-v1: the lesson's loop vs ours, time and env steps to solve.

    python benchmarks/reinforce_cartpole.py [--seeds 5] [--quick] [--json PATH]

Systems, run alternately on the same seeds with the lesson's hyperparameters (64-64 ReLU,
Adam lr 1e-3, gamma 0.99, normalized returns):

* lesson: the lesson's loop (71.5), re-typed below; one env, one episode per update;
* ours (a): ``train("reinforce")`` with the lesson's algorithm unchanged;
* ours (b): batched, BATCHED's episodes on a vector env per update.

All share one solved rule (benchmarks/_common.py): a deterministic 20-episode evaluation
after the first episode/update crossing each multiple of EVAL_EVERY env steps; solved at
a mean >= 475; evaluation time excluded. One torch thread for all (the trainer's default;
fastest for a 64-64 net on 2 cores).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch
import torch.nn as nn
import torch.optim as optim
from _common import Judge, Result, dump_json, machine, print_table
from torch.distributions import Categorical

from rlfoundations import train

EVAL_EVERY = 1000
EPISODES = 1500
BATCHED = {"num_envs": 16, "episodes_per_update": 16, "lr": 1e-2}  # tuned on seeds 0-2


class PolicyNetwork(nn.Module):  # the lesson's, verbatim
    def __init__(self, state_dim, action_dim, hidden=64):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, action_dim),
        )

    def forward(self, state):
        return Categorical(logits=self.net(state))


def greedy(policy: PolicyNetwork):
    """The deterministic (argmax) policy on a batch of observations."""
    @torch.no_grad()
    def act(obs):
        return policy.net(torch.as_tensor(obs)).argmax(-1).numpy()
    return act


def lesson(seed: int, episodes=EPISODES, gamma=0.99, lr=1e-3) -> Result:
    """The lesson's ``reinforce()`` (printing left out), plus seeding and the solved rule:
    the lines marked ##."""
    torch.manual_seed(seed)  ##
    env = gym.make("CartPole-v1")
    state_dim = env.observation_space.shape[0]
    action_dim = env.action_space.n
    policy = PolicyNetwork(state_dim, action_dim)
    optimizer = optim.Adam(policy.parameters(), lr=lr)
    judge, steps = Judge("CartPole-v1", seed, greedy(policy), EVAL_EVERY), 0  ##
    judge.start()  ##
    for ep in range(episodes):
        state, _ = env.reset(seed=seed if ep == 0 else None)  ## seed the first reset
        log_probs, rewards = [], []
        done = False
        while not done:
            state_t = torch.FloatTensor(state)
            dist = policy(state_t)
            action = dist.sample()
            log_probs.append(dist.log_prob(action))
            state, reward, terminated, truncated, _ = env.step(action.item())
            rewards.append(reward)
            done = terminated or truncated
        returns = []
        G = 0
        for r in reversed(rewards):
            G = r + gamma * G
            returns.insert(0, G)
        returns = torch.tensor(returns)
        returns = (returns - returns.mean()) / (returns.std() + 1e-8)
        loss = -sum(lp * G for lp, G in zip(log_probs, returns, strict=True))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        steps += len(rewards)  ##
        if judge.after_update(steps):  ##
            break  ##
    return judge.result("lesson")  ##


def ours(name: str, seed: int, **settings) -> Result:
    s = train("reinforce", env="CartPole-v1", seed=seed, eval_every=EVAL_EVERY,
              stop_when_solved=True, episodes=EPISODES, save=False, quiet=True, **settings)
    solved = s["solved"]
    return Result(name, "CartPole-v1", seed, solved,
                  s["solved_at_train_wall_s"] if solved else s["train_wall_s"],
                  s["solved_at_env_steps"] if solved else s["env_steps"], s["final_eval_mean"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1")
    parser.add_argument("--quick", action="store_true", help="2 seeds: a smoke run")
    parser.add_argument("--json", metavar="PATH", help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    info = machine()
    print(f"# {info['cpu']}, {info['cores']} cores, torch {info['torch']}, "
          f"gymnasium {info['gymnasium']}, {info['date']}")
    print("# ours (b) batched: " + ", ".join(f"{k}={v}" for k, v in BATCHED.items()))
    runs = {"lesson loop": lambda s: lesson(s),
            "ours (a) unchanged": lambda s: ours("ours (a)", s),
            "ours (b) batched": lambda s: ours("ours (b)", s, **BATCHED)}
    results: dict[str, list[Result]] = {name: [] for name in runs}
    for seed in range(2 if args.quick else args.seeds):
        order = list(runs) if seed % 2 == 0 else list(reversed(runs))  # alternate the order
        for name in order:
            r = runs[name](seed)
            results[name].append(r)
            print(f"seed {seed} {name}: {'solved' if r.solved else 'UNSOLVED'} "
                  f"{r.time_s:.2f} s {r.env_steps} steps (eval {r.eval_mean:.1f})", flush=True)
    print_table(f"REINFORCE CartPole-v1: train s / env steps to solve (20-episode "
                f"deterministic eval >= 475, every {EVAL_EVERY} steps)",
                results, "lesson loop", "lesson/ours")
    dump_json(args.json, info, [r for rs in results.values() for r in rs],
              eval_every=EVAL_EVERY, episodes=EPISODES, batched=BATCHED)


if __name__ == "__main__":
    main()
