"""Gain tuning for the geometric controller through differentiable rollouts (issue 4).

Modules: :mod:`tuning.scenarios` (batched scenario groups), :mod:`tuning.loss` (rollout loss,
forward/reverse gradients), :mod:`tuning.optimize` (optax loop, certified mode, ES baseline),
:mod:`tuning.figures`, :mod:`tuning.cli` (``geoquad tune``), :mod:`tuning.bench_grad_modes`.
"""
