# One policy step's action (the bus topic policy_action), joints in JointState's name order.
std_msgs/Header header      # stamp: the newest sensor data in the observation, wall clock
apf_msgs/BusHeader bus
float32[6] raw              # model outputs after clipping
float32[6] q_target_rad     # joint targets, rad
uint32 policy_id
uint32 flags                # shm_types::action_flags
uint64 obs_start_ns         # CLOCK_MONOTONIC ns, as the four below
uint64 obs_built_ns
uint64 inference_start_ns
uint64 inference_end_ns
uint64 imu_seq              # bus sequence number of the IMU sample behind the observation
uint64 joint_seq            # and of the joint state
float32[3] command          # velocity command: forward m/s, sideways m/s, yaw rate rad/s
uint32 episode_step
