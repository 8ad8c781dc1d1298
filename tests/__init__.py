"""femcapsule's test suite (a package, so that tests.fuzz and tests.conftest import by name)."""
