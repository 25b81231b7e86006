"""whonet-sim: synthetic drives of a front-wheel-drive hatchback as CAN logs with ground truth.

It stands in for the paper's IO-VNBD dataset: routes for the paper's scenarios
(:mod:`whonetd.sim.routes`), the car's kinematics, rolling radius and slip
(:mod:`whonetd.sim.vehicle`), the sensors (:mod:`whonetd.sim.sensors`), and a deterministic
.asc writer in the reference layout (:mod:`whonetd.sim.asc`).

    >>> from whonetd.sim import simulate, write_drive
    >>> drive = simulate("motorway", 60.0, seed=1, ideal_tyres=True, slip=False)
    >>> write_drive(drive, "motorway.asc")  # also writes motorway.csv
"""

from whonetd.sim.drive import TRUTH_COLUMNS, Drive, DriveParams, simulate, write_drive
from whonetd.sim.routes import CHALLENGING, LONG, SCENARIOS

__all__ = [
    "CHALLENGING",
    "LONG",
    "SCENARIOS",
    "TRUTH_COLUMNS",
    "Drive",
    "DriveParams",
    "simulate",
    "write_drive",
]
