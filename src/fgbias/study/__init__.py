"""The study: the grid of model-versus-sky mismatch tests, run as a cached graph of tasks.

Generic execution layer (independent of the physics):

- :mod:`fgbias.study.tasks`     :class:`~fgbias.study.tasks.Task`, keyed by a hash of its inputs and code
- :mod:`fgbias.study.cache`     :class:`~fgbias.study.cache.ResultCache`, verified result folders
- :mod:`fgbias.study.executors` :func:`~fgbias.study.executors.run_tasks` on serial, local, Dask or MPI workers
"""
