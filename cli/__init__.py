"""The console apps: ``gaussianad-data`` (:mod:`cli.data`: synth, check, build-occ, shard, verify, inspect,
show, score), ``gaussianad-train`` (:mod:`cli.train`) and ``gaussianad-eval`` (:mod:`cli.eval`).

Every command reports a failure the same way (:mod:`cli.errors`): one line ``error: <what is wrong>
| file: <path> | sample: <token>`` on stderr, no traceback, and one of these exit codes:

====  =====================================================================================
code  meaning
====  =====================================================================================
0     success
1     bad input data (``DataError``: a file missing, corrupt or inconsistent); also a run that
      ends with failures it reports: ``check`` found the default path cannot run, ``verify``
      found a bad shard, ``build-occ`` had a failed scene (or, with ``--strict``, any problem),
      ``build-occ --executor ray`` without Ray
2     usage error, from click / typer: an unknown option, a value not among the choices (the
      message lists them), a bad number, a path that does not exist, an unknown override key, a
      ``--config`` file that is missing, malformed or holds an unknown key, a resume whose
      configuration differs from its checkpoint's
3     ``gaussianad-train`` only: training diverged (more non-finite steps than
      ``train.max_nonfinite``)
====  =====================================================================================

Usage errors print click's usage block instead of the ``error:`` line. The same table is in
``docs/cli.md``.
"""
