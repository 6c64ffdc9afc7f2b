"""The stages as a table (:mod:`~gsrecon.pipeline.stages`) and ``gsrecon run``, which chains them
(:mod:`~gsrecon.pipeline.run`)."""

from gsrecon.pipeline.run import STEPS, RunConfig, Step, load_run_config, run
from gsrecon.pipeline.stage import Stage, StageReport
from gsrecon.pipeline.stages import STAGES

__all__ = ["STAGES", "STEPS", "RunConfig", "Stage", "StageReport", "Step", "load_run_config", "run"]
