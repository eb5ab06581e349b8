"""Applications on top of the pipeline: the experiments of the method (:mod:`.experiments`) and the
``needle-plan`` command line (:mod:`.cli`)."""
