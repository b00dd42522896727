"""The local executor: the stages in this process, with one engine."""

from __future__ import annotations

from tread_local.engine import Engine
from tread_local.executors.plan import BackendFactory, Executed, Executor, RunPlan
from tread_local.runner import run_stages


class LocalExecutor(Executor):
    def execute(self, plan: RunPlan, make_backend: BackendFactory | None) -> Executed:
        engine = Engine(plan.spec, make_backend)
        try:
            report = run_stages(
                plan.config,
                plan.source,
                plan.episodes,
                plan.stages,
                engine=engine,
                out=plan.out,
                retry_failed=plan.retry_failed,
                console=plan.console,
            )
        finally:
            engine.close()
        return Executed([report], report.seconds)
