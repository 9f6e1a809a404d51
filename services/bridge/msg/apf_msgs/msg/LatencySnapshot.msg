# Percentiles of one stage's latency histogram, cumulative since its publisher started
# (the bus topic latency).
std_msgs/Header header      # stamp: when the snapshot was taken, wall clock
apf_msgs/BusHeader bus
string stage
uint64 count
uint64 min_ns
uint64 p50_ns
uint64 p90_ns
uint64 p99_ns
uint64 p999_ns
uint64 max_ns
uint64 mean_ns
uint64 interval_count       # samples in the last snapshot interval
uint64 interval_ns          # that interval's length
