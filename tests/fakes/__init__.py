"""In-process test doubles for the bench: a fake OBC behind a fake serial port
(:mod:`fakes.fake_port`) and a sink that keeps what the link records (:mod:`fakes.fake_sink`).

``tests/conftest.py`` puts ``tests/`` on ``sys.path``: tests import ``from fakes.fake_port import
FakeObc``.
"""
