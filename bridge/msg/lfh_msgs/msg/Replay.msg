# One sample of an edited force played back by lfh annotate --replay (lfh/<robot>/replay),
# published beside the force it sends to the device, at the recorded timing.
#
# header.stamp is the recorded sample time (the session's clock, as on the force key);
# header.frame_id the frame of the forces (the device driver's, world). t is that sample
# time [s]; rho_hat the editor's scale there (the GP mean, unclipped, as the editor draws it);
# force0 the recorded force F0 [N] and force the played force rho_hat F0 [N] (a 2-D session's
# padded with z = 0).

std_msgs/Header header
float64 t
float64 rho_hat
float64[3] force0
float64[3] force
