"""Built-in predictors; importing this package registers them (see stopnet.prediction).

Each module below registers one or more names with ``register_predictor``; add a line per module.
"""

from stopnet.predictors import constant_velocity, oracle  # noqa: F401
from stopnet.predictors import stopnet_model  # noqa: F401
