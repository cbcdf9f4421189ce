import protocol  # noqa: F401  -- first: one BLAS thread per process (protocol/__init__.py)
