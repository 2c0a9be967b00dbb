# One haptic-loop step with every QP input (lfh/<robot>/sample), so a
# recording can be re-solved exactly offline.
#
# header.stamp is the sample time; t is the loop time [s] since the loop
# started. Vectors have dim = len(x_p) entries (dim in {2, 3}).

# Status bits (lfh_casadi.qp.status.Status): the CBF-QP's (1..8), the generated
# solver's (16, 32) and the haptic loop's (64).
uint32 STATUS_OK = 0
uint32 STATUS_RELAXED = 1
uint32 STATUS_DEGENERATE = 2
uint32 STATUS_BAD_INPUT = 4
uint32 STATUS_SOLVER_FAILED = 8
uint32 STATUS_SATURATED = 16
uint32 STATUS_BAD_ARGUMENT = 32
uint32 STATUS_WATCHDOG = 64

std_msgs/Header header
float64 t
float64[] x_p
float64[] x_v
float64[] x_vd
float64[] u_ref
# the rows the QP used; constraints.header.stamp is when they were computed
ConstraintArray constraints
# the gains the QP used; constraints.group indexes gains.k1 / gains.k2
Gains gains
# force gain [N/(m/s^2)] and reference time constant dt_ref [s]
float64 k_f
float64 dt_ref
# haptic force k_f (u_cbf - u_ref) [N]
float64[] force_n
uint32 status
uint64 seq
# force limit |F| <= f_max [N] the loop clipped the force to (NaN: unknown).
# Added last: a sample recorded before it has no such field and reads as unknown.
float64 f_max
