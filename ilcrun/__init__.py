"""ilcrun: iterative learning control experiments for underactuated compliant arms."""

__version__ = "0.1.0"
SCHEMA_VERSION = 1

__all__ = ["__version__", "SCHEMA_VERSION"]
