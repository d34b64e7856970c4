"""hgcrn-jax: HeteroGCN motion forecasting in JAX/Flax.

Data flows one way: ``io`` reads scenarios (numpy), ``graph`` builds the padded dynamic
heterogeneous graphs (numpy), ``schema`` defines the arrays both sides share, ``model`` is
pure JAX, and ``train``/``eval`` drive it.
"""

from hgcrn_jax.hostenv import use_xla_flags

use_xla_flags()  # before the first JAX computation: XLA's CPU flags (see hostenv)

__version__ = "0.1.0"
