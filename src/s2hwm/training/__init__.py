"""Training infrastructure: replay, driver, loop, checkpoints, logging, evaluation.

Nothing is imported here, so env subprocesses that import `s2hwm.training.envs` stay light.
Entry points: `s2hwm.training.loop.train` and `s2hwm.training.eval_run.evaluate`.
"""
