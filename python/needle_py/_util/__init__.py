"""Helpers that know nothing of the pipeline: argument checks (:mod:`.arrays`), atomic file writes
(:mod:`.files`), optional dependencies (:mod:`.extras`), polygon geometry (:mod:`.geometry`), the option vocabularies (:mod:`.choices`),
progress bars (:mod:`.progress`), executors (:mod:`.parallel`) and Dask clusters (:mod:`.cluster`).
Private: users import the stages, not these."""
