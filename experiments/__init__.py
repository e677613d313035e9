"""The paper's experiments, one script each (``python -m experiments.<name> [--quick]``).

Each writes JSON and figures under ``experiments/results/<name>/``. ``--quick`` sizes are those
of the test suite (one episode configuration, ``EpisodeConfig(steps=150)``, chunks of 4), so that
every method compiles once per process and the tests share the compiled programs.
"""
