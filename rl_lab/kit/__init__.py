"""The algorithm kit: the pieces a batched torch agent is made of, each written once.

Every piece holds R runs at once, run axis first, and keeps to one contract:

* **Per-run randomness.** A piece that draws takes its numbers from the runs' own
  streams (:class:`rl_lab.agents.base.UniformStreams`, :class:`~rl_lab.agents.base.NormalStreams`),
  never from torch's or numpy's global generator, so run k's numbers depend on its seed only,
  never on R or on its neighbours in the batch.
* **Runs never mix.** Every reduction is over a run's own rows; a step that some runs skip
  (a mask) leaves theirs bit for bit unchanged.
* **One state protocol.** ``state_dict()`` returns plain tensors, arrays and numbers that
  ``torch.save`` and ``torch.load(weights_only=True)`` take as they are, and
  ``load_state_dict(state)`` continues exactly where it was (resume is bit-identical).

The pieces:

* buffers: :mod:`rl_lab.kit.replay` (a replay buffer of any observation and action shape,
  n-step returns and prioritized replay as options), :mod:`rl_lab.kit.prioritized` (proportional prioritized replay's
  per-run sum trees, probabilities and weights) and :mod:`rl_lab.kit.rollout` (the on-policy ``(R, T, E)``
  grid), with :mod:`rl_lab.kit.returns` (GAE, n-step and Monte-Carlo returns of a rollout);
* networks: :mod:`rl_lab.kit.actor_critic` (the on-policy actor-critic and its orthogonal
  init), :mod:`rl_lab.kit.critics` (n Q-networks on (observation, action)),
  :mod:`rl_lab.kit.target` (target networks: hard copies and Polyak averages),
  :mod:`rl_lab.kit.distributions` (categorical, diagonal Gaussian, tanh-squashed Gaussian,
  the state-dependent gSDE Gaussian);
* optimizers: :mod:`rl_lab.kit.optim` (per-run Adam, RMSprop and SGD with their gradient
  buffers and state, a scheduled step size, one gradient step of a loss); the schedules
  themselves are :mod:`rl_lab.schedules`;
* the two bases: :mod:`rl_lab.kit.off_policy` (collect, store, then ``update(batch) ->
  metrics``) and :mod:`rl_lab.kit.on_policy` (collect a rollout, then ``update()``). The stacked
parameters themselves (R copies of any module, their forward and per-run gradients, Adam's
arithmetic, clipping) are :mod:`rl_lab.batched.stacked`; the few-run numerics (constants as
arrays, denormals) are :mod:`rl_lab.batched.numerics`.
"""
