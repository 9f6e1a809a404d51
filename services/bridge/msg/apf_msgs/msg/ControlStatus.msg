# Control's state and counters, every tick (the bus topic control_status).
std_msgs/Header header      # stamp: the tick's wake-up time, wall clock
apf_msgs/BusHeader bus
uint32 state                # shm_types::SafetyState: 0 passive, 1 stand-up, 2 policy, 3 damping
string state_name
uint32 reason               # shm_types::StateReason code
string reason_name
uint32 fault_flags          # shm_types::fault_flags active now
uint32 active_policy_id     # 0: none
uint64 state_since_ns       # when the state was entered, CLOCK_MONOTONIC ns
uint64 ticks
uint64 missed_ticks         # overrun_ticks + late_wakeup_ticks
uint64 overrun_ticks
uint64 late_wakeup_ticks
uint64 stale_actions
uint64 invalid_actions
uint64 policy_swaps
uint32 estop_latched        # 1 while a software e-stop is latched
uint32 enable_source        # shm_types::enable_sources
uint64 operator_commands
uint64 rejected_commands
uint64 send_failures
uint64 foreign_samples
uint64 link_reopens
uint64 unchecked_actions
uint32 lock_state           # shm_types::lock_states: 0 free, 1 slewing, 2 locked
string lock_state_name
int32 lock_phase_error_ns   # the tick's filtered offset from where the IMU lock wants it; positive: later
uint64 lock_lead_ns         # how long after an IMU sample's arrival the lock places the tick
uint64 lock_losses          # falls back to the free grid because the IMU went quiet
