"""Episodes through the registry's own stages in this process: no dask, no cache (tools, benchmarks, tests).

``python -m pipeline adapt`` runs the stages of :func:`pipeline.registry.default_pipeline` as a cached task
graph; the tools that need one episode's intermediate results (the fidelity benchmark, the ControlNet's
training pairs) call the same :class:`~pipeline.dag.StageSpec` functions here, in dependency order, so there
is one way to get from a recording to an ingested, posed, filtered or adapted episode.

Frames stay in RAM here (no ``frames_dir`` in the context's options, see
:func:`pipeline.registry.frame_allocator`): the caller gets plain arrays and no files to clean up. Pass
``options={"frames_dir": DIR}`` to :func:`episode_context` to have them written to files in DIR instead
(memory maps; a file goes when its array does).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pipeline.dag import EpisodeSource, PipelineSpec, RunContext
from pipeline.registry import default_pipeline


def episode_context(dataset_root: str | Path, salvage: bool = False, options: Mapping[str, Any] | None = None,
                    ) -> RunContext:
    """The run context of a dataset folder: its ``dataset.yaml`` and ``calibration.yaml`` parsed."""
    from schemas.calibration import load_calibration
    from schemas.config import DatasetPaths, load_dataset_config

    paths = DatasetPaths(Path(dataset_root))
    return RunContext(dataset_root=paths.root, config=load_dataset_config(paths.dataset_yaml),
                      calibration=load_calibration(paths.calibration_yaml), salvage=salvage,
                      options=dict(options or {}))


def scan_sources(ctx: RunContext, files: list[Path] | None = None, spec: PipelineSpec | None = None
                 ) -> Iterator[EpisodeSource]:
    """The episodes of ``files`` (default: the dataset's recordings), in the pipeline's output order."""
    from schemas.config import DatasetPaths

    scan = (spec or default_pipeline()).scan
    index = 0
    for path in files if files is not None else DatasetPaths(ctx.dataset_root).recordings():
        for k, span in enumerate(scan.fn(ctx, Path(path))):
            label = scan.label(span) if scan.label is not None else str(getattr(span, "label", f"{path.name}#{k}"))
            yield EpisodeSource(index=index, label=label, file=Path(path), span=span, root_key="")
            index += 1


def run_episode_stages(ctx: RunContext, source: EpisodeSource, upto: str = "visual",
                       spec: PipelineSpec | None = None) -> dict[str, Any]:
    """Run ``upto`` and the stages it reads (only those) on one episode; stage name -> output.

    ``spec``: default :func:`~pipeline.registry.default_pipeline` of ``ctx.options["visual"]``
    (``passthrough`` unless set). Resources (kinematics, renderers, reference) are this process's.
    """
    spec = spec or default_pipeline(ctx.options.get("visual", "passthrough"))
    needed = {upto}
    for stage in reversed(spec.stages):  # dependency order reversed: a stage's readers come after it
        if stage.name in needed:
            needed.update(stage.inputs)
    spec.stage(upto)  # KeyError for an unknown stage
    values: dict[str, Any] = {}
    for stage in spec.stages:
        if stage.name in needed:
            values[stage.name] = stage.fn(ctx, source, *[values[d] for d in stage.inputs])
    return values
