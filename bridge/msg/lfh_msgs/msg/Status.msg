# Health of one bus node (lfh/<robot>/status/<node>), about 1 Hz.
#
# rate_names[i] runs at rates_hz[i]; counter_names[i] has counter_values[i]
# (e.g. "dropped/lfh/r1/cmd_vel/malformed"). watchdog is one of WATCHDOG_*.

uint8 WATCHDOG_OK = 0
uint8 WATCHDOG_WARN = 1
uint8 WATCHDOG_TRIPPED = 2

std_msgs/Header header
string node
string[] rate_names
float64[] rates_hz
string[] counter_names
uint64[] counter_values
uint8 watchdog
string message
