# State of one inchworm piezo axis (one per axis node). SI units throughout.

# Which clamp is engaged (engaged_clamp).
uint8 CLAMP_NC=0         # normally-closed clamp engaged
uint8 CLAMP_NU=1         # normally-unclamped clamp engaged
uint8 CLAMP_SWITCHING=2  # clamp hand-over in progress

# Controller mode (mode).
uint8 MODE_DISABLED=0
uint8 MODE_HOLDING=1
uint8 MODE_TRACKING=2
uint8 MODE_MOVING=3
uint8 MODE_FAULT=4

std_msgs/Header header
string axis               # axis name, e.g. "x" or "y"
float64 position          # m, measured
float64 setpoint          # m
float64 error             # m, setpoint - position
float64 velocity          # m/s
float64 extender_signal   # V, 0-10, extender piezo drive
float64 clamp_signal      # V, 0-10, clamp piezo drive
uint8 engaged_clamp       # one of CLAMP_*
uint32 switch_count       # number of clamp switches since start
uint8 mode                # one of MODE_*
string fault              # empty when healthy
bool homed                # axis zero referenced (index found by ~/home); true where homing is not required
builtin_interfaces/Time stop_stamp  # header stamp of the newest stop (an empty ~/trajectory) this axis has carried out (its receipt time if the stop had none); zero before the first. A streamer that stamps its stops knows from it that a stop, and every chunk it sent before, are done with
