"""Pipeline stages, the runner and the pure metric kernels (``loopgap.pipeline.metrics``)."""
