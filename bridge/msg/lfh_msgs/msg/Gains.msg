# CBF gains per constraint group (lfh/<robot>/gains), published on change.
#
# Group g (0-based index into the arrays) is named group_names[g] and has
# clearance gain k1[g] [1/s^2] and approach-rate gain k2[g] [1/s], both > 0.
# source says where the gains come from (e.g. "nominal", "fit:<run id>").

std_msgs/Header header
string[] group_names
float64[] k1
float64[] k2
string source
