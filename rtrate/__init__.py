"""rtrate: brake pressure change rate from a laminar tube and an isothermal container."""

__version__ = "0.1.0"
