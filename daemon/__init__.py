"""sepa: real-time control daemon for planar 2-DoF parallel robots.

Keep this module free of imports: `drivers` imports the leaf module `sepa.robots`
and must not pull in the loop, the controllers or the CLI by doing so.
"""

__version__ = "0.1.0"

#: Version of the configuration file layout (key `schema_version` in every config).
CONFIG_SCHEMA_VERSION = 1
#: Version of the MCAP log layout (metadata `sepa.log_schema_version`). 1: message log times are
#: the loop time (ns since t_s = 0); 2: they are wall-clock Unix ns (start_wall_time_ns + loop
#: time) and the JSON channels' schemas type every field. Both are read.
LOG_SCHEMA_VERSION = 2
