"""Built-in predictors; importing this package registers them (see stopnet.prediction).

Each module below registers one or more names with ``register_predictor``; add a line per module.
"""

import stopnet.predictors.constant_velocity  # noqa: F401
import stopnet.predictors.oracle  # noqa: F401
import stopnet.predictors.stopnet_model  # noqa: F401
