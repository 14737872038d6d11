"""The ``station`` command line: ``main`` parses, each command group module calls one function.

Entry point ``station.cli.main:main`` (also ``python -m station.cli``).
"""
