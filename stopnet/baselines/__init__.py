"""Baseline encoders with StopNet's MultiPath decoder: raster (whole-scene BEV CNN) and the
agent-centric PointNet (CBP) and VectorNet encoders. Importing the package registers them as
"raster", "pointnet" and "vectornet" in ``stopnet.model.registry``."""

from stopnet.baselines import pointnet, raster, vectornet  # noqa: F401  (registers the models)
