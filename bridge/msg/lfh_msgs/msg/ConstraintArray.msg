# CBF constraint rows at one instant (lfh/<robot>/constraints).
#
# Flat parallel arrays, row-major, for m rows in dim dimensions:
#   h[i]                       barrier value of row i [m]; h >= 0 is safe
#   grad[i*dim + a]            dh_i/dx_p[a] [1]
#   hess[(i*dim + a)*dim + b]  d2h_i/(dx_p[a] dx_p[b]) [1/m]
#   group[i]                   group index of row i (selects the gains), >= 0
# so len(h) = len(group) = m, len(grad) = m*dim, len(hess) = m*dim*dim.
# Positions are in header.frame_id; header.stamp is the time the rows hold for.

std_msgs/Header header
uint8 dim
float64[] h
float64[] grad
float64[] hess
int32[] group
