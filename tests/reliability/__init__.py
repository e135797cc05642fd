"""The fault campaign (`make reliability`): injectors that act through real paths, and a runner.

Not collected by `make test` (no test_*.py here); tests/test_deploy_reliability.py smoke-tests
the injectors. See README.md for what each fault does and what it must show.
"""
