"""What a run leaves behind: figures (:mod:`.plots`, matplotlib imported only when drawing) and the
report with its files (:mod:`.report`: ``report.md``, ``result.json``, ``plans.npz``, figures); a 3-D
insertion as a VTK time series (:mod:`.vtk`)::

    save_pipeline_result(result, "out/run")
"""

from .report import FIGURES, register_system_figure, result_dict, save_experiment_report, save_pipeline_result
from .vtk import write_markups_curve, write_plans_vtk, write_vtk_series

__all__ = [
    "FIGURES",
    "register_system_figure",
    "result_dict",
    "save_experiment_report",
    "save_pipeline_result",
    "write_markups_curve",
    "write_plans_vtk",
    "write_vtk_series",
]
