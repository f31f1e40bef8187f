"""The reference StopNet model: what training and evaluation run, and what the fast path must equal.

Read top to bottom: ``points`` (batch -> sparse points) -> ``pillars`` (PillarEncoder) -> ``backbone``
(ResNet + upsampling) -> ``occupancy_head`` and ``patches`` + ``trajectory_head`` (MultiPath), assembled
in ``stopnet.model.stopnet.StopNet`` with ``forward(batch, timing)``; ``losses``, ``anchors``, ``render`` (current and
future occupancy), ``config`` (presets), ``registry``. The inference fast path, ``stopnet.fast``, has one
module per stage here with the same name, computing the same function from the same weights.
"""
