"""Support code of the test suite: hypothesis strategies, process helpers, security helpers, the MuJoCo model.

Imported as ``tests.support.<module>``; nothing here is a test. The drive conformance suite
itself ships with the project (``hil.conformance``) so that ``spm drive-check`` can run it.
"""
