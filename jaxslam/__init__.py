"""jaxslam: RFS occupancy-grid SLAM, a Rao-Blackwellised particle filter in JAX."""

from jaxslam.spec import (  # noqa: F401
    FilterSpec,
    GridSpec,
    Params,
    Scan,
    SensorSpec,
    default_params,
    validate_params,
)

__version__ = "0.1.0"
