"""Baseline encoders with StopNet's MultiPath decoder: raster (whole-scene BEV CNN) and the
agent-centric PointNet (CBP) and VectorNet encoders, registered as "raster", "pointnet" and
"vectornet" in ``stopnet.model.registry`` when their modules are imported (the registry imports them
on the first lookup of an unknown name). The package itself imports nothing, so that StopNet's own
modules may use the shared pieces (``decoder.StateEmbedding``) without an import cycle."""
