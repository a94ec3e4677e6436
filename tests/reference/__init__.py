"""Reference implementations the tests compare the packages' fast paths with (imported by the
tests as ``reference``: pytest puts ``tests/`` on the import path, as for ``test_codec``)."""
