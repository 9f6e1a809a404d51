# A process's sign of life, about 10 Hz (the bus topic heartbeat).
std_msgs/Header header      # stamp: when it was sent, wall clock
apf_msgs/BusHeader bus
string process
uint32 pid
uint32 state                # 0 running, 1 failing
uint64 started_ns           # CLOCK_MONOTONIC ns
uint64 errors
