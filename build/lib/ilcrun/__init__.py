"""ilcrun: iterative learning control experiments for underactuated compliant arms."""

__version__ = "0.1.0"
SCHEMA_VERSION = 2  # 2: certificate on the trial's grid (/diagnostics samples, dt), discrete closed-loop eigenvalues

__all__ = ["__version__", "SCHEMA_VERSION"]
