# Targets and gains control sent to the actuators (the bus topic joint_command), joints in
# JointState's name order.
std_msgs/Header header      # stamp: the observation behind the command, wall clock
apf_msgs/BusHeader bus
float32[6] q_des_rad
float32[6] dq_des_rad_s
float32[6] kp_nm_rad
float32[6] kd_nm_s_rad
float32[6] tau_ff_nm
uint32 mode                 # shm_types::CommandMode: 0 disabled, 1 damping, 2 position PD, 3 torque
uint32 policy_id
uint64 action_seq
uint64 tick
