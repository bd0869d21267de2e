"""Batch mapping and evaluation of many scenes (``opengs-fusion batch SPEC --out DIR``).

Flow: :mod:`.spec` parses the TOML SPEC -> :mod:`.engines` runs one :func:`.job.run_scene` per scene (local
processes or Ray tasks) -> :mod:`.report` writes ``summary.json`` / ``summary.csv`` / ``report.html``. Each job
reuses the ``map`` command's library functions and the evaluation protocol of ``opengs_fusion.eval``; see
:mod:`.job` for a scene's folder and how it resumes.

Public API::

    load_spec(path) -> BatchSpec; SceneSpec; SpecError
    run_batch(spec, out, engine="local", jobs=None, threads=None, address=None, ...) -> BatchResult
    run_scene(scene, out, JobConfig(threads, checkpoint_every)) -> dict     # one scene, in this process
    write_report(out, rows) -> dict
"""

from opengs_fusion.batch.driver import BatchResult, run_batch
from opengs_fusion.batch.job import JobConfig, run_scene
from opengs_fusion.batch.report import write_report
from opengs_fusion.batch.spec import BatchSpec, SceneSpec, SpecError, load_spec, parse_spec

__all__ = ["BatchResult", "BatchSpec", "JobConfig", "SceneSpec", "SpecError", "load_spec", "parse_spec",
           "run_batch", "run_scene", "write_report"]
