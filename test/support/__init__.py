"""
What the tests share, imported by them as ``support.<module>`` (test/ is on ``sys.path``).

- :mod:`support.paths`: the repository's directories and files.
- :mod:`support.waiting`: the one family of bounded waits (``wait_for``, ``wait_until``,
  ``wait_future``).
- :mod:`support.processes`: child processes: their environment, starting and stopping them.
- :mod:`support.ros`: spinning executors in threads, collecting a topic.
- :mod:`support.observers`: the system tests' own nodes (an axis client, the stage observer)
  and the stage checks more than one test file runs.
- :mod:`support.devices`: a scripted I/O device and the emulator's settings for the tests.
- :mod:`support.schemas`: the small parameter schema the schema tests check.

Fixtures stay in ``test/conftest.py``; nothing here is a test (pytest collects none of it).
"""
