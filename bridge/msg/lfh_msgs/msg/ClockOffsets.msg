# Clock offsets of a rig's hosts as the recorder measured them over the bus
# (channel lfh/<robot>/clock_offsets of a recording). The recorder writes them into its own
# recording only: they are never put on the bus.
#
# header.stamp is the recorder's wall clock at the measurement (the recording's log clock);
# header.frame_id is empty. hosts[i]'s clock was offset_ns[i] ahead of the recorder's: a stamp
# t from a node of hosts[i] is t - offset_ns[i] on the recording's clock. rtt_ns[i] is the
# round trip of the exchange kept (the one with the shortest of several): the offset's error
# is at most half of it.

std_msgs/Header header
string[] hosts
int64[] offset_ns
int64[] rtt_ns
