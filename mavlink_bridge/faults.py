"""Where the lockstep branch's modules import the link faults from until they import from the
modules that hold them (`fault_settings`, `faulty_link`, `simulated_link`): vehicle_sim/lockstep.py,
edgempc/run_settings.py and edgempc/edge_cmd.py. Nothing else may import this module; delete it
once those three do not.
"""

from mavlink_bridge.fault_settings import LinkFaults
from mavlink_bridge.faulty_link import FaultyLink
from mavlink_bridge.simulated_link import SimulatedLink

__all__ = ["FaultyLink", "LinkFaults", "SimulatedLink"]
