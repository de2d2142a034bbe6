"""The online SLAM pipeline for real logs: motion filter, evolutionary scan-to-submap matching,
loop closure and a GTSAM pose graph."""
