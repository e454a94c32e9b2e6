"""The conversion pipeline: the only package that knows dask.

- ``pipeline.dag``: stage specs, cache keys, the per-episode task graph;
- ``pipeline.registry``: the real stages registered for the DAG (scan -> ingest -> encoder_to_pose
  -> visual -> filter), and the benchmark's decode + write floor;
- ``pipeline.cache``: content-addressed stage outputs (``.npy`` memory maps + JSON);
- ``pipeline.executor``: synchronous, LocalCluster or an existing scheduler;
- ``pipeline.run``: ``adapt()`` (atomic output, sequential in-order writing, run report);
- ``pipeline.cli`` / ``python -m pipeline``: ``adapt``, ``push``, ``bench``;
- ``fixtures.fakes``: synthetic episodes and stand-in stages for tests.
"""
