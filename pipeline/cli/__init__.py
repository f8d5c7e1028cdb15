"""The ``asap`` command line (``pipeline.cli.main:main``): one module per command group.

Nothing imports this package but the console script and tests: it is the composition root.
"""
