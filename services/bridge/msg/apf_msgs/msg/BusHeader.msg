# The runtime's own message header, as the bus carried it (shm_types::Header): the
# publisher's sequence number and its stamps on the robot's monotonic clock.
uint64 seq              # per-publisher sequence number, from 1
uint64 sample_time_ns   # when the data was sampled, CLOCK_MONOTONIC ns
uint64 publish_time_ns  # when it was handed to shared memory, CLOCK_MONOTONIC ns
uint32 publisher        # the publishing process (shm_types::PublisherId)
