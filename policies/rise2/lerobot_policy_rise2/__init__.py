"""LeRobot plugin: the RISE-2 policy of the AirExo-2 paper (`--policy.type=rise2`).

Importing this package registers `RISE2Config` under the name "rise2". LeRobot resolves the policy class
(`modeling_rise2.RISE2Policy`) and the processors (`processor_rise2.make_rise2_pre_post_processors`) from
the config's module by naming convention, so they are imported lazily.
"""

from .configuration_rise2 import WORKSPACE_PRESETS, RISE2Config

__all__ = ["RISE2Config", "WORKSPACE_PRESETS"]
__version__ = "0.1.0"
