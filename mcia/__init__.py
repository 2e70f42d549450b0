"""mcia: large-scale multi-character interaction synthesis in pure JAX.

Layout follows the method (docs/METHOD.md): ``mcia.data`` (BVH, loaders, dataset) ->
``mcia.representation`` (InterGen's 262 features a frame) -> ``mcia.diffusion``
(two-character model, sampler, training) -> interaction space and environment ->
planner and PPO -> evaluation. Nothing imports "upwards".
"""

__version__ = "0.1.0"
