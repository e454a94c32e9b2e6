"""The conversion pipeline: the only package that knows dask.

- ``pipeline.dag``: stage specs, cache keys, the per-episode task graph;
- ``pipeline.registry``: the real stages registered for the DAG (scan -> ingest -> encoder_to_pose
  -> filter -> visual), and the benchmark's decode + write floor;
- ``pipeline.resources``: what the stages are handed (kinematic chains, renderers, diffusion models,
  the empty-workspace reference), built once per process;
- ``pipeline.episode``: one episode through the same stages in this process (tools, benchmarks);
- ``pipeline.cache``: content-addressed stage outputs (``.npy`` memory maps + JSON);
- ``pipeline.executor``: synchronous, LocalCluster or an existing scheduler;
- ``pipeline.run``: ``adapt()`` (atomic output, sequential in-order writing, run report);
- ``pipeline.qa``: the QA videos and contact sheets, the refined robot's flicker;
- ``pipeline.cli`` / ``python -m pipeline``: ``adapt``, ``push``, ``bench``.

The layers below (and who may import whom): docs/ARCHITECTURE.md.
"""
