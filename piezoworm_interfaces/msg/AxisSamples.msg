# Every control sample of one axis over one interval, in order, with no gaps (published by the
# axis node's ~/samples at about 100 Hz: 100 samples per message at 10 kHz). SI units.
#
# Sample i of this message (0 <= i < len(position)) was taken at
#   first_sample_time + i * sample_period
# on the axis node's ROS clock, and is sample number first_index + i of the loop. Consecutive
# messages continue each other: the next message's first_index is this first_index +
# len(position), unless samples were lost in between; then `gap` says how many were lost
# (a gap is marked, never hidden: the missing samples are not interpolated).

std_msgs/Header header                      # stamp: ROS time of the newest (last) sample
string axis                                 # axis name, e.g. "x" or "y"
builtin_interfaces/Time first_sample_time   # ROS time of sample 0
float64 sample_period                       # s between samples (1 / sample_rate_hz)
uint64 first_index                          # loop sample number of sample 0
uint32 gap                                  # samples lost between the previous message and this one
uint8 mode                                  # AxisState MODE_* at the last sample
bool homed                                  # the axis' zero is referenced (see AxisState)
uint32 switch_count                         # clamp switches since start, at the last sample

float64[] position          # m, measured (encoder)
float64[] setpoint          # m, reference
float64[] error             # m, setpoint - position
float64[] extender_signal   # V, 0-10
float64[] clamp_signal      # V, 0-10
uint8[] engaged_clamp       # AxisState CLAMP_*
