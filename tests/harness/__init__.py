"""Test harnesses that drive a real server: the stateful fuzzer, the chaos soak and the load run.

The tests import them (`from harness import fuzz`); each also runs on its own for the long
runs the docs quote, e.g. `.venv/bin/python tests/harness/chaos.py --seconds 300`.
"""
