"""ilcrun: iterative learning control experiments for underactuated compliant arms."""

__version__ = "0.1.0"
SCHEMA_VERSION = 3  # 2: certificate on the trial's grid (/diagnostics samples, dt), discrete closed-loop eigenvalues;
#                     3: self-describing (units, descriptions, dimension scales, t hard-linked, UTF-8 table text)

__all__ = ["__version__", "SCHEMA_VERSION"]
