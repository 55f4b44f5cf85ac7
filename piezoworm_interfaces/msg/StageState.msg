# State of the XY stage (two axes). SI units throughout.

# Stage mode (mode).
uint8 MODE_IDLE=0
uint8 MODE_HOLDING=1
uint8 MODE_MOVING=2
uint8 MODE_PROFILE=3
uint8 MODE_FAULT=4

std_msgs/Header header
float64 x                 # m, measured
float64 y                 # m, measured
float64 setpoint_x        # m
float64 setpoint_y        # m
float64 error_x           # m, setpoint_x - x
float64 error_y           # m, setpoint_y - y
float64 tracking_error    # m, sqrt(error_x^2 + error_y^2) (the paper's eq. 11)
float64 rms_error         # m, RMS of tracking_error over the active or last profile
float64 progress          # 0-1, fraction of the active move or profile done
uint8 mode                # one of MODE_*
string fault              # empty when healthy
