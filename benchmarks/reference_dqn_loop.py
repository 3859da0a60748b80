"""The CartPole article's DQN loop, one run, written the article's way (the yardstick).

Written from the article ("Introduction to Reinforcement Learning for Robot Developers", "Practical Implementation of Learning Using
the DQN Algorithm", its main.py and get_action): one ``gym.make("CartPole-v1")``,
epsilon-greedy actions from the Q-network, ``agent.update(obs, action, reward,
next_obs, terminated)`` after every env step (a gradient step on a minibatch of
32 from a deque replay buffer of 10,000, once it holds a batch), and the target
network synced ``if episode % sync_interval == 0`` (sync_interval = 20) after
each episode. Hyperparameters as in the article's agent: 2 x 128 ReLU MLP, Adam
lr 5e-4, gamma 0.98, epsilon 0.1, MSE loss on y = r + gamma (1 - terminated)
max_a' Q_target(s', a'). rl-lab does not import this file; the benchmark runs it
as a separate process, as a user would run the article's script.

    python benchmarks/reference_dqn_loop.py --steps 20000 --seed 0 [--threads 1]

prints one JSON line: steps, seconds, steps_per_s, episodes, last returns.
"""

from __future__ import annotations

import argparse
import json
import random
import time
from collections import deque

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class QNet(nn.Module):
    def __init__(self, action_size: int):
        super().__init__()
        self.l1 = nn.Linear(4, 128)
        self.l2 = nn.Linear(128, 128)
        self.l3 = nn.Linear(128, action_size)

    def forward(self, x):
        x = F.relu(self.l1(x))
        x = F.relu(self.l2(x))
        return self.l3(x)


class ReplayBuffer:
    def __init__(self, buffer_size: int, batch_size: int):
        self.buffer = deque(maxlen=buffer_size)
        self.batch_size = batch_size

    def add(self, state, action, reward, next_state, done):
        self.buffer.append((state, action, reward, next_state, done))

    def __len__(self):
        return len(self.buffer)

    def get_batch(self):
        data = random.sample(self.buffer, self.batch_size)
        state = np.stack([x[0] for x in data])
        action = np.array([x[1] for x in data])
        reward = np.array([x[2] for x in data])
        next_state = np.stack([x[3] for x in data])
        done = np.array([x[4] for x in data]).astype(np.int32)
        return state, action, reward, next_state, done


class DQNAgent:
    def __init__(self, device: str = "cpu"):
        self.gamma = 0.98
        self.lr = 0.0005
        self.epsilon = 0.1
        self.buffer_size = 10000
        self.batch_size = 32
        self.action_size = 2
        self.device = device
        self.replay_buffer = ReplayBuffer(self.buffer_size, self.batch_size)
        self.qnet = QNet(self.action_size).to(device)
        self.qnet_target = QNet(self.action_size).to(device)
        self.optimizer = torch.optim.Adam(self.qnet.parameters(), lr=self.lr)

    def get_action(self, state: np.ndarray) -> int:
        if np.random.rand() < self.epsilon:
            return np.random.choice(self.action_size)
        state_as_tensor = torch.tensor(state[np.newaxis, :], dtype=torch.float32, device=self.device)
        with torch.no_grad():
            qs = self.qnet(state_as_tensor)
        return qs.argmax().item()

    def update(self, state, action, reward, next_state, done):
        self.replay_buffer.add(state, action, reward, next_state, done)
        if len(self.replay_buffer) < self.batch_size:
            return
        state, action, reward, next_state, done = self.replay_buffer.get_batch()
        state = torch.tensor(state, dtype=torch.float32, device=self.device)
        action = torch.tensor(action.astype(np.int64), device=self.device)
        reward = torch.tensor(reward, dtype=torch.float32, device=self.device)
        next_state = torch.tensor(next_state, dtype=torch.float32, device=self.device)
        done = torch.tensor(done, dtype=torch.float32, device=self.device)

        qs = self.qnet(state)
        q = qs[np.arange(self.batch_size), action]
        with torch.no_grad():
            next_q = self.qnet_target(next_state).max(1)[0]
        target = reward + (1 - done) * self.gamma * next_q
        loss = F.mse_loss(q, target)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()

    def sync_qnet(self):
        self.qnet_target.load_state_dict(self.qnet.state_dict())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000, help="env steps (transitions) to run")
    ap.add_argument("--episodes", type=int, default=3000, help="episode cap (the article's 3000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--returns-out", default=None, help="write the episode returns here, one per line")
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)

    env = gym.make("CartPole-v1")
    agent = DQNAgent("cpu")
    sync_interval = 20
    returns, steps = [], 0
    start = time.perf_counter()
    for episode in range(args.episodes):
        observation, info = env.reset(seed=args.seed + episode if episode == 0 else None)
        done, total_reward = False, 0.0
        while not done:
            action = agent.get_action(observation)
            next_obs, reward, terminated, truncated, info = env.step(action)
            agent.update(observation, action, reward, next_obs, terminated)
            observation = next_obs
            total_reward += reward
            steps += 1
            done = terminated or truncated or steps >= args.steps
        returns.append(total_reward)
        if episode % sync_interval == 0:
            agent.sync_qnet()
        if steps >= args.steps:
            break
    wall = time.perf_counter() - start
    if args.returns_out:
        np.savetxt(args.returns_out, returns, fmt="%g")
    print(json.dumps({"steps": steps, "seconds": wall, "steps_per_s": steps / wall, "episodes": len(returns),
                      "last_returns_mean": float(np.mean(returns[-20:])), "threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
