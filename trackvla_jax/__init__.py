"""trackvla-jax: TrackVLA++ as pure JAX functions.

The paper's functional pieces import on their own, without pulling in the models or the simulator::

    from trackvla_jax import polar_cot, tim, pooling
"""

__version__ = "0.1.0"
