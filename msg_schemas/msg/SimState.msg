# The true physical state of the CartPole after a step (sim -> observer, recorder, evaluation).
# The robot never subscribes to this topic: it only knows what the observer sends.

std_msgs/Header header     # stamp: sim time of this state
uint32 episode             # episode id: 0 for the first episode of a run, +1 at every reset
uint32 step                # step index within the episode, 0 = the state right after reset
float64 x                  # cart position, m
float64 x_dot              # cart velocity, m/s
float64 theta              # pole angle from vertical, rad (positive = leaning right)
float64 theta_dot          # pole angular velocity, rad/s
int8 action                # action applied to reach this state (-1 at step 0)
uint8 action_codebook_bits # codebook_bits of the Action applied (what the robot had received for that step,
                           # 0 = none): the observer's feedback when the Action itself is late. 255 = unknown
                           # (step 0, an interruption marker, a real-time fallback action)
float32 reward             # control reward of this state (paper's reward + survival offset), 0 at step 0
bool terminated            # the cart left the track or the pole fell past 12 degrees: episode over
bool truncated             # the 500-step cap was reached: episode over
bool deadline_missed       # real-time mode: the action for this step arrived late and the fallback (repeat the last action) was applied
bool interrupted           # lockstep: no action came within the sim's action timeout (robot or observer died): the episode ends here, cut short; this marker repeats the last published state (action -1, reward 0) and gets no features
uint8[8] tag               # authentication: HMAC-SHA256 of the run key over every CDR byte before it, truncated
                           # to 8 bytes (dfc_ros/nodes/auth.py); all zero when the run has authentication off.
                           # Link overhead: never counted in the payload bits
