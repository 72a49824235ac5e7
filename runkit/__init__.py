"""Run plumbing shared by the ``weathergen``, ``enhance`` and ``paper`` command lines (torch-free).

- :mod:`runkit.clitypes`: the CLI conventions (exit status 1 / 2, one-line errors, sizes, help
  with defaults);
- :mod:`runkit.atomicio`: atomic writes (temporary name, fsync, rename) and out-of-space errors
  that name the file;
- :mod:`runkit.runlock`: one writer per output folder (lock files naming their holder);
- :mod:`runkit.interrupt`: Ctrl-C and SIGTERM stop a run the same way.

It imports nothing from the packages above it, so each of them may import it.
"""
