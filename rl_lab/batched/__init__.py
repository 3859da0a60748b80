"""Batching over runs: the numerics under every agent, with one contract.

An experiment's R runs advance as one computation. This package is where the arithmetic
that makes that fast and exact lives, so that an algorithm file (:mod:`rl_lab.agents`) and
the kit's pieces (:mod:`rl_lab.kit`) hold none of it:

* :mod:`rl_lab.batched.stacked`: R copies of any ``torch.nn.Module`` as one ``(R, P)``
  tensor; the reference path (``torch.func.functional_call`` under ``vmap``, autograd of the
  summed per-run losses), the fast paths (a module's own ``stacked_forward``; the
  hand-written ReLU MLP forward and backward, :class:`~rl_lab.batched.stacked.ReluMLPStack`),
  per-run Adam's arithmetic with its fused kernel (:class:`~rl_lab.batched.stacked.StackedAdam`),
  per-run gradient clipping;
* :mod:`rl_lab.batched.regression`: a stacked Q-network's TD regression (loss and gradient),
  hand-written for the ReLU MLP, ``torch.func`` otherwise;
* :mod:`rl_lab.batched.heads`: the last layer of a stacked forward, with a faster dW for the
  narrow heads of policies and value functions (``NarrowLinear``);
* :mod:`rl_lab.batched.workers`: helper processes that take a share of the runs of one
  gradient step (``agent.workers``);
* :mod:`rl_lab.batched.numerics`: the few-run numpy paths (constants as arrays of their
  operands' shape) and denormal flushing;
* :mod:`rl_lab.batched.compiled`: an update's arithmetic as one ``torch.compile`` graph
  (``agent.compile=true``), equal to the eager path within float tolerance;
* :mod:`rl_lab.batched.graph_step`: PPO's whole minibatch step, Adam included, as one compiled graph.
* :mod:`rl_lab.batched.fused`: a whole env step as one compiled graph (``agent.compile=true``
  with DQN on CartPole), on the eager path's own state and draws, equal to it within float
  tolerance.

**The contract.** Every piece keeps these; each is tested where it is written.

1. *A run's numbers depend on its seed only.* Randomness comes from per-run numpy streams
   (:class:`rl_lab.agents.base.UniformStreams`), never from torch's or numpy's global
   generator; no reduction mixes two runs' rows; a run that a mask skips keeps its parameters
   and state bit for bit. So run k gives the same numbers in a batch of any R, beside any
   neighbours, in one process or split between processes (``runner.shards``,
   ``agent.workers``).
2. *A fast path is chosen automatically and checked against the reference path.* The choice
   depends on the module only (``stack_module`` picks the hand-written ReLU MLP for
   rl-lab's plain ReLU MLP, a ``stacked_forward`` where a module has one, ``vmap`` otherwise);
   tests hold each fast path to the reference within a stated tolerance, and to itself bit for
   bit across R.
3. *Batch shape never changes rounding.* Where a kernel rounds differently for another batch
   size, the shape is made independent of the neighbours: a range of one run is computed as a
   pair of copies of it (:class:`rl_lab.kit.on_policy.MinibatchStep`), variable-length batches
   are padded with zero-weight cells to a multiple of a fixed size (REINFORCE's ``PACK``), and
   Adam's segments are aligned to every vector width (``ADAM_ALIGN``).
4. *Slow floats are flushed.* Updates run under :func:`rl_lab.batched.numerics.flush_denormals`
   (a dead unit's Adam moments decay into denormals, which x86 computes many times slower);
   it changes no number that is not denormal.
5. *Resume is bit-identical.* Every piece's state is plain tensors, arrays and numbers
   (``torch.load(weights_only=True)``); loading it continues exactly where it was.

The compiled paths keep points 1, 4 and 5 on their own, and point 2 with a tolerance instead of
bits: fused loops sum in another order than eager kernels (:mod:`rl_lab.batched.compiled`,
:mod:`rl_lab.batched.fused`).

Changing float order on purpose (a new fast path, another summation order) is allowed: the
commit re-stores ``benchmarks/digests.json`` with the before/after summaries in its message.
"""
