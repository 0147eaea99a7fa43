"""``flowkit eval``: the paper's comparisons in simulation (task success, grasp-point accuracy, transfer).

Sits on top of :mod:`flowkit.deploy` (closed-loop rollouts) and :mod:`flowkit.train` (decision-state metrics):
:mod:`~flowkit.eval.methods` registers the compared methods, :mod:`~flowkit.eval.run` runs a suite
(:func:`run_suite`), :mod:`~flowkit.eval.report` writes ``report.md`` with the paper's Tables I-III.
"""

from flowkit.eval.config import SUITES, EvalSuiteConfig, read_methods_file
from flowkit.eval.methods import (
    Method,
    MissingCheckpointError,
    available_methods,
    get_method,
    register_method,
)


def run_suite(cfg: EvalSuiteConfig, **kw):
    """Run (or resume) a suite; see :func:`flowkit.eval.run.run_suite`."""
    from flowkit.eval.run import run_suite as _run

    return _run(cfg, **kw)


def evaluate(cfg: EvalSuiteConfig, **kw):
    """Run the suite and write its report: ``(EvalResult, path of report.md)``."""
    from flowkit.eval.report import write_report

    result = run_suite(cfg, **kw)
    return result, write_report(result, cfg.out)


__all__ = ["SUITES", "EvalSuiteConfig", "Method", "MissingCheckpointError", "available_methods", "evaluate",
           "get_method", "read_methods_file", "register_method", "run_suite"]
