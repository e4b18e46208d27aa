"""Plain helpers the tests import (functions, classes, constants); fixtures live in the conftest files."""
