"""Planners: (Scene, Prediction, route) -> Plan, for the closed loop and for logged scenes.

* ``planners.base``: the ``Planner`` protocol and the ``Plan`` dataclass.
* ``planners.candidates``: route path frame and vectorised candidate ego trajectories.
* ``planners.occupancy_planner``: scores candidates on the predicted occupancy grids (cost flat in the agent count).
* ``planners.trajectory_planner``: scores candidates against every agent's predicted modes (cost grows with agents).
* ``planners.no_prediction``: IDM-like following of what is visible now.
* ``planners.control``: speed P-control + pure pursuit for highway-env's bicycle.
* ``planners.rules``: red lights and lane directions, shared by every planner.
* ``planners.action_modes``: what an RL policy's action means (continuous, meta-actions, residual on the occupancy planner).
* ``planners.features`` / ``planners.sb3_policy``: the SB3 policy on occupancy images (trained by ``python -m eval.train_sb3``; safetensors + JSON, bundled ones in ``planners/policies/``).
"""
