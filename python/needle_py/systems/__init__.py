"""Systems that implement the contract (:mod:`needle_py.contract`) on the generic Python paths.

:class:`NeedleSystem` (``needle``) wraps the needle simulator through the Python API, the worked
example of the contract and the check of the Rust fast paths, and :class:`NeedleSystem3` (``needle3``)
the 3-D needle, through which the method runs in 3-D (its Monte Carlo in the core);
:class:`ManipulationSimulator`
(``manipulation``, with scikit-fem: ``pip install ".[manipulation]"``) is the paper's second scenario,
a planar tissue slice pushed so that a lesion meets a biopsy needle, from a
:class:`ManipulationScene`.
"""

from .manipulation import ConvergenceError, ManipulationScene, ManipulationSimulator, ManipulationState
from .needle import NeedleSystem
from .needle3 import NeedleSystem3

__all__ = [
    "ConvergenceError",
    "ManipulationScene",
    "ManipulationSimulator",
    "ManipulationState",
    "NeedleSystem",
    "NeedleSystem3",
]
