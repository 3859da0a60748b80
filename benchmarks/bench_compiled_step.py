"""How fast could one compiled program step the article's DQN? A measurement for issue 33, printed.

A prototype, not rl-lab's agent: the CartPole article's DQN (2 x 128 ReLU MLP, Adam 5e-4,
gamma 0.98, replay 10,000, batch 32, one update per env step, epsilon 0.1) for R runs, with the
whole env step in one function of tensors: CartPole's physics (Gymnasium's Euler step, the
next-step autoreset from starts drawn ahead), epsilon-greedy acting, the replay's insert and
uniform sample, the TD loss with its backward written out for the ReLU MLP, Adam, and each
run's episode bookkeeping. Its randomness is drawn ahead in blocks from per-run numpy
generators, as rl-lab's streams are, so the function itself draws nothing.

The step is three functions (act and step the env; the TD loss and gradient of a sampled
minibatch; Adam and the target's sync), with the replay's insert between the first two.
Six variants run, each on one torch thread: all eager; each function under
``torch.compile(fullgraph=True)`` (Inductor's C++ on the CPU); compiled but with Adam as
torch's fused kernel updating the parameters in place, outside the graphs; and the whole step as
one graph that writes parameters, Adam's moments, the replay and the envs in place
(:class:`OneGraph`), with Adam in it, with Adam as the fused kernel after it, and with 4 steps
in each call (as ``lax.scan`` runs many). They take turns (``--rounds``), a share of the steps
each, so that the machine's drifts fall on all alike. Beside them,
in the same invocation, rl-lab's own command for the same runs on one core
(``experiment=cartpole_dqn_article runner.threads=1 agent.workers=1``, its training loop's
env steps/s from the summary). Printed: env steps/s of each, the compile time, and each
piece's time per step. Simplifications, which make it an upper bound of
what the design gives rather than a port: the target network is synced every 400 env
steps of a run instead of every 20th episode, and a step that only resets a sub-env is
still written to its replay (rl-lab masks it).

    python benchmarks/bench_compiled_step.py [--runs 10] [--steps 3000] [--rounds 5] [--skip-rl-lab]
        [--jax /tmp/jaxvenv/bin/python ../shared/yardsticks/jax_dqn.py]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench_common import machine  # benchmarks/

from rl_lab.cli import keep_freed_memory
from rl_lab.envs.cartpole import physics_tensors

RL_LAB = str(Path(sys.executable).with_name("rl-lab"))
HIDDEN, CAPACITY, BATCH, GAMMA, LR, EPSILON, SYNC_EVERY = 128, 10_000, 32, 0.98, 5e-4, 0.1, 400
BETA1, BETA2, ADAM_EPS = 0.9, 0.999, 1e-8
PIECES = ("act and env step", "replay insert", "TD loss and gradient", "Adam and target")
# Gymnasium's CartPole constants, in physics_tensors' order
CONSTANTS = (9.8, 0.1, 1.1, 0.5, 0.05, 0.02, 2.4, 12 * 2 * np.pi / 360, 10.0)
MAX_STEPS = 500


def init_params(rngs: list[np.random.Generator]) -> list[torch.Tensor]:
    """Each run's MLP 4-128-128-2, torch.nn.Linear's uniform init drawn from its own generator."""
    shapes = [(4, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, 2)]
    out = []
    for fan_in, fan_out in shapes:
        bound = 1 / np.sqrt(fan_in)
        out.append(torch.tensor(np.stack([g.uniform(-bound, bound, (fan_in, fan_out)) for g in rngs]), dtype=torch.float32))
        out.append(torch.tensor(np.stack([g.uniform(-bound, bound, fan_out) for g in rngs]), dtype=torch.float32))
    return out


def forward(p: list[torch.Tensor], x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    w1, b1, w2, b2, w3, b3 = p
    h1 = torch.relu(torch.baddbmm(b1[:, None], x, w1))
    h2 = torch.relu(torch.baddbmm(b2[:, None], h1, w2))
    return torch.baddbmm(b3[:, None], h2, w3), h1, h2


def td_grads(p, target, s, a, r, s2, term):
    """The mean squared TD error of each run's minibatch and its gradient, backward by hand."""
    w1, b1, w2, b2, w3, b3 = p
    q, h1, h2 = forward(p, s)
    q_next = forward(target, s2)[0].amax(dim=-1)
    y = r + GAMMA * (1.0 - term) * q_next
    q_sa = q.gather(-1, a[..., None])[..., 0]
    td = q_sa - y
    dq = torch.zeros_like(q).scatter(-1, a[..., None], (2.0 / BATCH) * td[..., None])
    dh2 = torch.bmm(dq, w3.transpose(1, 2)) * (h2 > 0)
    dh1 = torch.bmm(dh2, w2.transpose(1, 2)) * (h1 > 0)
    grads = [torch.bmm(s.transpose(1, 2), dh1), dh1.sum(1), torch.bmm(h1.transpose(1, 2), dh2), dh2.sum(1),
             torch.bmm(h2.transpose(1, 2), dq), dq.sum(1)]
    return (td * td).mean(dim=1), grads


def act_and_step(state, steps, prev_done, next_start, ep_return, params, u):
    """Every run's epsilon-greedy action and CartPole's step (next-step autoreset): the transition."""
    R = state.shape[0]
    obs = state.to(torch.float32)
    q = forward(params, obs[:, None])[0][:, 0]
    greedy = (q[:, 1] > q[:, 0]).to(torch.int64)
    action = torch.where(u[:, 0] < EPSILON, (u[:, 1] >= 0.5).to(torch.int64), greedy)
    stepped, term = physics_tensors(state.t(), action, CONSTANTS)  # Gymnasium's CartPole Euler step
    stepped = stepped.t()
    steps = steps + 1
    trunc = steps >= MAX_STEPS
    # next-step autoreset: a sub-env done last step starts its next episode from its drawn start
    new_state = torch.where(prev_done[:, None], next_start, stepped)
    reward = torch.where(prev_done, 0.0, torch.ones(R))
    term, trunc = term & ~prev_done, trunc & ~prev_done
    steps = torch.where(prev_done, 0, steps)
    done = term | trunc
    ep_return = torch.where(prev_done, 0.0, ep_return) + reward
    return obs, action, reward, new_state, term, steps, done, ep_return


def sampled_td(params, target, rb_s, rb_a, rb_r, rb_s2, rb_term, size, u):
    """A uniform minibatch of each run's replay and its TD loss and gradient."""
    R = params[0].shape[0]
    slots = (u[:, 2:] * size[:, None]).to(torch.int64)
    pick = (torch.arange(R)[:, None], slots)
    return td_grads(params, target, rb_s[pick], rb_a[pick], rb_r[pick], rb_s2[pick], rb_term[pick])


def adam_and_sync(params, grads, target, m, v, t):
    """Adam on every run's parameters, then the target's periodic copy."""
    t = t + 1
    correction1, correction2 = 1 - BETA1 ** t, 1 - BETA2 ** t
    new_params, new_m, new_v = [], [], []
    for p, g, mi, vi in zip(params, grads, m, v):
        mi = BETA1 * mi + (1 - BETA1) * g
        vi = BETA2 * vi + (1 - BETA2) * g * g
        new_params.append(p - LR * (mi / correction1) / ((vi / correction2).sqrt() + ADAM_EPS))
        new_m.append(mi)
        new_v.append(vi)
    sync = (t % SYNC_EVERY) == 0
    target = [torch.where(sync, p, tp) for p, tp in zip(new_params, target)]
    return new_params, target, new_m, new_v, t


class Prototype:
    """R runs of the prototype; ``compiled``: its three functions each under ``torch.compile(fullgraph=True)``.
    The replay's insert is eager (in place, one row per run), between them; Adam out of place makes
    fresh parameter tensors every step. :class:`OneGraph` is the whole step as one graph instead."""

    def __init__(self, runs: int, compiled: bool, fused_adam: bool = False, seed: int = 0):
        wrap = (lambda f: torch.compile(f, fullgraph=True, dynamic=False)) if compiled else (lambda f: f)
        self.act_and_step, self.sampled_td, self.adam_and_sync = map(wrap, (act_and_step, sampled_td, adam_and_sync))
        if fused_adam:  # torch's fused Adam kernel, in place on the parameters, outside the graphs
            self.adam_and_sync = self._fused_adam_and_sync
            self._adam_steps = [torch.tensor(0.0) for _ in range(6)]
        self.R, self.rngs = runs, [np.random.default_rng(seed + k) for k in range(runs)]
        self.params = init_params(self.rngs)
        self.target = [p.clone() for p in self.params]
        self.m, self.v = [torch.zeros_like(p) for p in self.params], [torch.zeros_like(p) for p in self.params]
        self.t = torch.tensor(0.0)
        self.state = self._starts()
        self.next_start = self._starts()
        self.steps, self.prev_done = torch.zeros(runs, dtype=torch.int64), torch.zeros(runs, dtype=torch.bool)
        self.ep_return = torch.zeros(runs)
        self.replay = [torch.zeros(runs, CAPACITY, 4), torch.zeros(runs, CAPACITY, dtype=torch.int64),
                       torch.zeros(runs, CAPACITY), torch.zeros(runs, CAPACITY, 4), torch.zeros(runs, CAPACITY)]
        self.ptr, self.size = 0, torch.zeros(runs, dtype=torch.int64)  # the runs insert in lockstep
        self.returns: list[float] = []
        self.seconds = dict.fromkeys(PIECES, 0.0)  # where a step's time goes

    def _fused_adam_and_sync(self, params, grads, target, m, v, t):
        torch._foreach_add_(self._adam_steps, 1)  # the step count the bias corrections use (torch.optim.Adam's order)
        torch._fused_adam_(params, list(grads), m, v, [], self._adam_steps, lr=LR, beta1=BETA1, beta2=BETA2,
                           weight_decay=0.0, eps=ADAM_EPS, amsgrad=False, maximize=False)
        t = t + 1
        if int(t) % SYNC_EVERY == 0:
            for tp, p in zip(target, params):
                tp.copy_(p)
        return params, target, m, v, t

    def _starts(self) -> torch.Tensor:
        """Each run's next episode start, drawn ahead from its own generator (CartPoleEnv.reset's draw)."""
        return torch.tensor(np.stack([g.uniform(-0.05, 0.05, 4) for g in self.rngs]))

    def run(self, steps: int, block: int = 500) -> float:
        start = time.perf_counter()
        for first in range(0, steps, block):
            n = min(block, steps - first)
            u = torch.tensor(np.stack([g.random((n, 2 + BATCH)) for g in self.rngs], axis=1), dtype=torch.float32)
            for i in range(n):
                t0 = time.perf_counter()
                obs, action, reward, new_state, term, self.steps, done, self.ep_return = self.act_and_step(
                    self.state, self.steps, self.prev_done, self.next_start, self.ep_return, self.params, u[i])
                t1 = time.perf_counter()
                for buf, row in zip(self.replay, (obs, action, reward, new_state.to(torch.float32),
                                                  term.to(torch.float32))):
                    buf[:, self.ptr] = row
                self.ptr = (self.ptr + 1) % CAPACITY
                self.size = torch.clamp(self.size + 1, max=CAPACITY)
                t2 = time.perf_counter()
                _, grads = self.sampled_td(self.params, self.target, *self.replay, self.size, u[i])
                t3 = time.perf_counter()
                self.params, self.target, self.m, self.v, self.t = self.adam_and_sync(
                    self.params, grads, self.target, self.m, self.v, self.t)
                t4 = time.perf_counter()
                for piece, seconds in zip(PIECES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                    self.seconds[piece] += seconds
                self.state, self.prev_done = new_state, done
                if bool(done.any()):  # rare: the finished episodes' returns, and fresh starts drawn ahead
                    self.returns += self.ep_return[done].tolist()
                    self.next_start = torch.where(done[:, None], self._starts(), self.next_start)
        return time.perf_counter() - start


def whole_step(params, target, m, v, replay, ptr, size, state, steps, prev_done, next_start, ep_return, u,
               step_size, bias2_sqrt):
    """The whole env step as one function that writes its state in place: acting and CartPole's
    step, the replay's insert (``index_copy_`` at ``ptr``), the sampled TD gradient and Adam. Adam's
    bias corrections come in as numbers computed outside: inside the graph, Inductor recomputed
    ``beta ** t`` in every iteration of the parameter loop, which made Adam the step's slowest kernel."""
    obs, action, reward, new_state, term, new_steps, done, new_return = act_and_step(
        state, steps, prev_done, next_start, ep_return, params, u)
    at = ptr.reshape(1)
    for buf, row in zip(replay, (obs, action, reward, new_state.to(torch.float32), term.to(torch.float32))):
        buf.index_copy_(1, at, row[:, None])
    size.copy_(torch.clamp(size + 1, max=CAPACITY))
    ptr.copy_((ptr + 1) % CAPACITY)
    _, grads = sampled_td(params, target, *replay, size, u)
    if m is not None:  # Adam in the graph; m None: the gradients go back to torch's fused kernel after it
        for p, g, mi, vi in zip(params, grads, m, v):
            mi.lerp_(g, 1 - BETA1)
            vi.mul_(BETA2).addcmul_(g, g, value=1 - BETA2)
            p.sub_(step_size * mi / (vi.sqrt() / bias2_sqrt + ADAM_EPS))
    state.copy_(new_state)
    steps.copy_(new_steps)
    prev_done.copy_(done)
    ep_return.copy_(new_return)
    return done, (grads if m is None else None)


def whole_steps(params, target, m, v, replay, ptr, size, state, steps, prev_done, next_start, ep_return, u_K,
                step_size_K, bias2_sqrt_K):
    """:func:`whole_step` K times in one graph (K = ``u_K.shape[0]``), as ``lax.scan`` runs the
    yardstick's steps: the call's own cost is paid once for K steps. Each step's done flags and
    returns come back, ``(K, R)``."""
    done_K, return_K = [], []
    for k in range(u_K.shape[0]):
        done_K.append(whole_step(params, target, m, v, replay, ptr, size, state, steps, prev_done, next_start,
                                 ep_return, u_K[k], step_size_K[k], bias2_sqrt_K[k])[0])
        return_K.append(ep_return.clone())
    return torch.stack(done_K), torch.stack(return_K)


class OneGraph(Prototype):
    """The prototype's step as one ``torch.compile`` graph (:func:`whole_step`) that updates the
    parameters, Adam's moments, the replay and the envs in place; the target's periodic copy, rare,
    stays outside. The replay's ``index_copy_`` along the slot axis compiles into a write of one row
    per run, not a copy of the buffer (Inductor's code has no loop over it)."""

    def __init__(self, runs: int, fused_adam: bool = False, per_call: int = 1, seed: int = 0):
        super().__init__(runs, compiled=False, fused_adam=fused_adam, seed=seed)
        self.fused_adam, self.per_call = fused_adam, per_call
        self.step = torch.compile(whole_step, fullgraph=True, dynamic=False)
        self.steps_k = torch.compile(whole_steps, fullgraph=True, dynamic=False)
        self.ptr = torch.zeros((), dtype=torch.int64)

    def run(self, steps: int, block: int = 500) -> float:
        if self.per_call > 1:
            return self._run_k(steps, block)
        start = time.perf_counter()
        for first in range(0, steps, block):
            n = min(block, steps - first)
            u = torch.tensor(np.stack([g.random((n, 2 + BATCH)) for g in self.rngs], axis=1), dtype=torch.float32)
            for i in range(n):
                t = float(self.t) + 1
                self.t += 1
                step_size = torch.tensor(LR / (1 - BETA1 ** t))
                bias2_sqrt = torch.tensor((1 - BETA2 ** t) ** 0.5)
                done, grads = self.step(self.params, self.target, None if self.fused_adam else self.m, self.v,
                                        self.replay, self.ptr, self.size, self.state, self.steps, self.prev_done,
                                        self.next_start, self.ep_return, u[i], step_size, bias2_sqrt)
                if grads is not None:
                    torch._foreach_add_(self._adam_steps, 1)
                    torch._fused_adam_(self.params, list(grads), self.m, self.v, [], self._adam_steps, lr=LR,
                                       beta1=BETA1, beta2=BETA2, weight_decay=0.0, eps=ADAM_EPS, amsgrad=False,
                                       maximize=False)
                if int(t) % SYNC_EVERY == 0:
                    for tp, p in zip(self.target, self.params):
                        tp.copy_(p)
                if bool(done.any()):
                    self.returns += self.ep_return[done].tolist()
                    self.next_start = torch.where(done[:, None], self._starts(), self.next_start)
        return time.perf_counter() - start

    def _run_k(self, steps: int, block: int) -> float:
        """K steps a call (``per_call``): a run ends at most one episode within K steps (CartPole's
        shortest episodes are longer), so the starts drawn ahead between calls suffice."""
        K, start = self.per_call, time.perf_counter()
        steps = max(K, steps // K * K)
        for first in range(0, steps, block):
            n = min(block, steps - first) // K * K
            u = torch.tensor(np.stack([g.random((n, 2 + BATCH)) for g in self.rngs], axis=1), dtype=torch.float32)
            for i in range(0, n, K):
                t = float(self.t) + 1 + np.arange(K)
                self.t += K
                sizes = torch.tensor(LR / (1 - BETA1 ** t), dtype=torch.float32)
                sqrt2 = torch.tensor((1 - BETA2 ** t) ** 0.5, dtype=torch.float32)
                done_K, return_K = self.steps_k(self.params, self.target, self.m, self.v, self.replay, self.ptr,
                                                self.size, self.state, self.steps, self.prev_done, self.next_start,
                                                self.ep_return, u[i:i + K], sizes, sqrt2)
                if int(t[-1]) % SYNC_EVERY == 0:
                    for tp, p in zip(self.target, self.params):
                        tp.copy_(p)
                if bool(done_K.any()):
                    self.returns += return_K[done_K].tolist()
                    self.next_start = torch.where(done_K.any(0)[:, None], self._starts(), self.next_start)
        return time.perf_counter() - start


def rl_lab_rate(runs: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run([RL_LAB, "experiment=cartpole_dqn_article", f"runner.runs={runs}", "runner.episodes=40",
                               "runner.eval_episodes=0", "runner.eval_every=0", "tracking.enabled=false", "runner.threads=1",
                               "agent.workers=1", "runner.progress=none", f"hydra.run.dir={tmp}/out"],
                              capture_output=True, text=True, cwd=tmp)
    if proc.returncode != 0:
        sys.exit(f"rl-lab failed:\n{proc.stderr[-3000:]}")
    return float(re.search(r"env steps \(([0-9.]+)/s\)", proc.stdout).group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--steps", type=int, default=3000, help="env steps per run, timed after a warm-up")
    ap.add_argument("--rounds", type=int, default=5, help="turns the variants take, each a share of the steps")
    ap.add_argument("--skip-rl-lab", action="store_true")
    ap.add_argument("--jax", nargs=2, metavar=("PYTHON", "JAX_DQN_PY"),
                    help="also the JAX yardstick (../shared/yardsticks/jax_dqn.py, its own venv's python), one "
                         "process of the same runs on one XLA thread")
    args = ap.parse_args()
    torch.set_num_threads(1)
    keep_freed_memory()  # as the rl-lab command does: a step's freed tensors stay on the heap
    print(machine())
    print(f"== the article's DQN, {args.runs} runs in one process, one torch thread, {args.steps} env steps per run")
    rates = {}
    variants = {"eager": dict(compiled=False), "compiled": dict(compiled=True),
                "compiled, Adam fused in place": dict(compiled=True, fused_adam=True)}
    variants["one graph, in place"] = dict(compiled=True, one_graph=True)
    variants["one graph, Adam fused in place"] = dict(compiled=True, one_graph=True, fused_adam=True)
    variants["one graph, 4 steps a call"] = dict(compiled=True, one_graph=True, per_call=4)
    protos, compile_s = {}, {}
    for name, how in variants.items():
        how = dict(how)
        if how.pop("one_graph", False):
            protos[name] = OneGraph(args.runs, fused_adam=how.get("fused_adam", False), per_call=how.get("per_call", 1))
        else:
            protos[name] = Prototype(args.runs, **how)
        compile_s[name] = protos[name].run(4)  # the first calls compile
        protos[name].seconds = dict.fromkeys(PIECES, 0.0)
    # the variants take turns, a share of the steps each round, so that a drift of the machine's
    # speed (here up to 1.5x within minutes) falls on all of them alike
    seconds = dict.fromkeys(variants, 0.0)
    for _ in range(args.rounds):
        for name, proto in protos.items():
            seconds[name] += proto.run(args.steps // args.rounds)
    steps = args.steps // args.rounds * args.rounds
    for name, proto in protos.items():
        rates[name] = args.runs * steps / seconds[name]
        extra = f", first calls {compile_s[name]:.1f} s (compiling)" if variants[name]["compiled"] else ""
        print(f"prototype, {name:30s} {rates[name]:9,.0f} env steps/s  ({seconds[name] / steps * 1e3:.3f} ms per step"
              f"{extra}; {len(proto.returns)} episodes, last 20 mean {np.mean(proto.returns[-20:]):.1f})")
        if not isinstance(proto, OneGraph):  # one graph's step is not split into pieces
            print("    per step: " + ", ".join(f"{piece} {t / steps * 1e3:.3f} ms" for piece, t in proto.seconds.items()))
    if args.jax:
        flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        proc = subprocess.run([args.jax[0], args.jax[1], str(args.runs), str(args.steps)], capture_output=True, text=True,
                              env={"XLA_FLAGS": flags, "PATH": "/usr/bin:/bin"})
        if proc.returncode != 0:
            sys.exit(f"the JAX yardstick failed:\n{proc.stderr[-2000:]}")
        rates["JAX yardstick"] = float(re.search(r"steps/s=([0-9.]+)", proc.stdout).group(1))
        print(f"JAX yardstick (jax_dqn.py, lax.scan over the steps, seeds vmapped): {rates['JAX yardstick']:9,.0f} env steps/s")
    if not args.skip_rl_lab:
        ours = rl_lab_rate(args.runs)
        print(f"rl-lab experiment=cartpole_dqn_article (40 episodes per run, one core): {ours:9,.0f} env steps/s in its loop")
        print("against rl-lab: " + ", ".join(f"{name} {rate / ours:.2f}x" for name, rate in rates.items()))


if __name__ == "__main__":
    main()
