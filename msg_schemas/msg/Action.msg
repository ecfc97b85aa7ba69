# The robot's control action for one step (robot -> sim), also fed back to the observer,
# which knows the robot's actions (the paper's observer-side POMDP).

std_msgs/Header header     # stamp: time the action was computed
uint32 episode             # episode id of the Features message this action answers
uint32 step                # step index the action is for (the same as that message's step)
uint8 action               # 0 = push left, 1 = push right
float32 prob_right         # the policy's probability of action 1 (push right)
float32 value              # the critic's value estimate of the robot's belief
uint8 codebook_bits        # bits per feature of the message the action was computed from (0 = none received)
uint8[8] tag               # authentication: HMAC-SHA256 of the run key over every CDR byte before it, truncated
                           # to 8 bytes (dfc_ros/nodes/auth.py); all zero when the run has authentication off.
                           # Link overhead: never counted in the payload bits
