"""Gain tuning for the geometric controller through differentiable rollouts (issue 4).

Modules: :mod:`geoquad_tuning.scenarios` (batched scenario groups), :mod:`geoquad_tuning.loss` (rollout loss,
forward/reverse gradients), :mod:`geoquad_tuning.optimize` (optax loop, certified mode, ES baseline),
:mod:`geoquad_tuning.figures`, :mod:`geoquad_tuning.cli` (``geoquad tune``), :mod:`geoquad_tuning.bench_grad_modes`.
"""
