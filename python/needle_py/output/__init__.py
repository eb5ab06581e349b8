"""What a run leaves behind: figures (:mod:`.plots`, matplotlib imported only when drawing) and the
report with its files (:mod:`.report`: ``report.md``, ``result.json``, ``plans.npz``, figures)::

    save_pipeline_result(result, "out/run")
"""

from .report import FIGURES, register_system_figure, result_dict, save_experiment_report, save_pipeline_result

__all__ = [
    "FIGURES",
    "register_system_figure",
    "result_dict",
    "save_experiment_report",
    "save_pipeline_result",
]
