//! scv-bridge: carries scv-stereo streams across hosts on Zenoh (binary `scv-zenoh`).
//!
//! - [`publish`]: each stream's disparity, depth, point cloud and camera info, read in place
//!   from the daemon's shared memory, put on Zenoh as ROS 2 topics in rmw_zenoh_cpp's wire
//!   format ([`rmw`], [`msgs`], [`cdr`]) and as plain compact keys ([`compact`]).
//! - [`feed`]: the other way: a ROS 2 stereo pair (`sensor_msgs/Image` left and right,
//!   matched by stamp, and their camera infos) sent to the daemon as frames.
//! - [`session`]: the Zenoh session, configured like rmw_zenoh_cpp's by default.
//!
//! docs/ros2.md is the user's reference; the bridge is a subscriber of the daemon like any
//! other, so stopping or crashing it never touches `scvd`.

pub mod cdr;
pub mod compact;
pub mod error;
pub mod feed;
pub mod msgs;
pub mod publish;
pub mod rmw;
pub mod session;
