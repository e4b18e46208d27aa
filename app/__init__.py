"""DASIP studio application: web app, database, jobs and the `dasip` CLI.

The one package that wires the libraries together: it imports `policy` and `classifiers`,
never the other way round.
"""

__version__ = "0.1.0"
