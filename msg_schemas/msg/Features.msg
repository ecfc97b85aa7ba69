# One observer -> robot message for one sim step: the 8 latent features of the current
# observation, quantized with the codebook the observer chose, as bit-packed codeword indices.
#
# How the robot learns that a step passed without a transmission:
# - lockstep mode: the observer publishes a Features message with codebook_bits = 0 and an
#   empty payload for every skipped step (0 payload bits; only the header crosses the wire),
#   so the robot acts once per step and never waits on a timeout;
# - real-time mode: a skipped step is silence; the robot acts on its own 50 Hz clock, phase
#   locked to the stamps of the messages it receives, and treats a step with no message as
#   "no transmission".

std_msgs/Header header     # stamp: time the observation was taken (sim state stamp); frame_id unused
uint32 episode             # episode id: 0 for the first episode of a run, +1 at every reset
uint32 step                # step index within the episode, 0 at reset
uint8 codebook_bits        # bits per feature v of the codebook used: 0 = no transmission, 1..6
uint8[] payload            # the 8 codeword indices, v bits each, MSB first, feature 0 first: exactly v bytes (empty when v = 0)
uint8[8] tag               # authentication: HMAC-SHA256 of the run key over every CDR byte before it, truncated
                           # to 8 bytes (dfc_ros/nodes/auth.py); all zero when the run has authentication off.
                           # Link overhead: never counted in the payload bits
