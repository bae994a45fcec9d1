//! rmw_zenoh_cpp's wire format (ROS 2 Jazzy and later): the key expression of a topic's data,
//! the liveliness tokens that make a node and its publishers and subscriptions visible to
//! `ros2 node list` / `ros2 topic list`, the QoS string inside those tokens, and the attachment
//! (sequence number, source timestamp, GID) every message carries.

use std::time::{SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};
use thiserror::Error;
use zenoh::bytes::ZBytes;
use zenoh_ext::{ZDeserializer, ZSerializer};

use crate::msgs::{self, TypeDef};

/// Nanoseconds since the Unix epoch on the system clock.
pub fn system_nanos() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// The liveliness admin space of rmw_zenoh_cpp.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// Bytes of a ROS 2 GID as rmw_zenoh_cpp carries it.
pub const GID_BYTES: usize = 16;

/// A ROS 2 name that cannot be used.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum NameError {
    /// Not a valid ROS 2 name.
    #[error(
        "{what} {name:?} is not a ROS 2 name: use letters, digits and underscores between slashes, not starting with a digit"
    )]
    Invalid {
        /// What the name names (node, namespace, topic).
        what: &'static str,
        /// The name.
        name: String,
    },
}

fn check_tokens(what: &'static str, name: &str, allow_empty: bool) -> Result<(), NameError> {
    let bad = || NameError::Invalid {
        what,
        name: name.to_string(),
    };
    let body = name.strip_prefix('/').unwrap_or(name);
    if body.is_empty() {
        return if allow_empty { Ok(()) } else { Err(bad()) };
    }
    for token in body.split('/') {
        let mut chars = token.chars();
        match chars.next() {
            Some(c) if c.is_ascii_alphabetic() || c == '_' => {}
            _ => return Err(bad()),
        }
        if !chars.all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(bad());
        }
    }
    Ok(())
}

/// Where a ROS 2 node lives: the domain, its namespace and its name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeName {
    /// `ROS_DOMAIN_ID`.
    pub domain_id: u32,
    /// `/` or `/a/b`.
    pub namespace: String,
    /// The node's name.
    pub name: String,
}

impl NodeName {
    /// Checks the names (the namespace gets its leading `/`).
    pub fn new(domain_id: u32, namespace: &str, name: &str) -> Result<Self, NameError> {
        let namespace = if namespace.starts_with('/') {
            namespace.trim_end_matches('/').to_string()
        } else {
            format!("/{}", namespace.trim_end_matches('/'))
        };
        check_tokens("namespace", &namespace, true)?;
        if name.contains('/') {
            return Err(NameError::Invalid {
                what: "node name",
                name: name.to_string(),
            });
        }
        check_tokens("node name", name, false)?;
        Ok(Self {
            domain_id,
            namespace: if namespace.is_empty() {
                "/".into()
            } else {
                namespace
            },
            name: name.to_string(),
        })
    }

    /// A topic name resolved against the node's namespace: absolute names stay, relative
    /// ones get the namespace in front.
    pub fn resolve_topic(&self, topic: &str) -> Result<String, NameError> {
        let full = if topic.starts_with('/') {
            topic.to_string()
        } else if self.namespace == "/" {
            format!("/{topic}")
        } else {
            format!("{}/{topic}", self.namespace)
        };
        let full = full.trim_end_matches('/').to_string();
        check_tokens("topic", &full, false)?;
        Ok(full)
    }
}

fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

fn namespace_field(namespace: &str) -> String {
    if namespace == "/" || namespace.is_empty() {
        "%".into()
    } else {
        mangle(namespace)
    }
}

/// `<domain>/<topic without its slashes at either end>/<dds type>/<type hash>`: where a
/// topic's messages are put.
pub fn topic_key(domain_id: u32, topic: &str, type_def: &TypeDef, type_hash: &str) -> String {
    format!(
        "{domain_id}/{}/{}/{type_hash}",
        topic.trim_matches('/'),
        msgs::dds_type_name(type_def)
    )
}

/// The key a subscription to `topic` listens on: every publisher of that type, whatever the
/// hash it announces (`*` for the hash).
pub fn topic_key_any_hash(domain_id: u32, topic: &str, type_def: &TypeDef) -> String {
    format!(
        "{domain_id}/{}/{}/*",
        topic.trim_matches('/'),
        msgs::dds_type_name(type_def)
    )
}

/// The liveliness token of a node.
pub fn node_token(node: &NodeName, zid: &str, node_id: u64) -> String {
    format!(
        "{ADMIN_SPACE}/{}/{zid}/{node_id}/{node_id}/NN/%/{}/{}",
        node.domain_id,
        namespace_field(&node.namespace),
        mangle(&node.name)
    )
}

/// A publisher ("MP") or a subscription ("MS").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndpointKind {
    /// `MP`.
    Publisher,
    /// `MS`.
    Subscription,
}

impl EndpointKind {
    fn tag(self) -> &'static str {
        match self {
            Self::Publisher => "MP",
            Self::Subscription => "MS",
        }
    }
}

/// Where one of the node's endpoints lives.
#[derive(Debug, Clone, Copy)]
pub struct Endpoint<'a> {
    /// The session's Zenoh id, as Zenoh prints it.
    pub zid: &'a str,
    /// The node's id within the session.
    pub node_id: u64,
    /// The endpoint's id within the session.
    pub entity_id: u64,
    /// Publisher or subscription.
    pub kind: EndpointKind,
    /// The fully qualified topic.
    pub topic: &'a str,
    /// Its message type.
    pub type_def: &'a TypeDef,
    /// The type's RIHS01 hash.
    pub type_hash: &'a str,
    /// Its QoS.
    pub qos: Qos,
}

/// The liveliness token of a publisher or subscription.
pub fn endpoint_token(node: &NodeName, e: &Endpoint<'_>) -> String {
    format!(
        "{ADMIN_SPACE}/{}/{}/{}/{}/{}/%/{}/{}/{}/{}/{}/{}",
        node.domain_id,
        e.zid,
        e.node_id,
        e.entity_id,
        e.kind.tag(),
        namespace_field(&node.namespace),
        mangle(&node.name),
        mangle(e.topic),
        msgs::dds_type_name(e.type_def),
        e.type_hash,
        e.qos.token_field()
    )
}

/// `RELIABLE` or `BEST_EFFORT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    /// Retries until delivered (ROS 2's default).
    Reliable,
    /// May drop.
    BestEffort,
}

/// `VOLATILE` or `TRANSIENT_LOCAL`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// Late joiners get only new messages (ROS 2's default).
    Volatile,
    /// Late joiners get the last `depth` messages.
    TransientLocal,
}

/// The QoS of an endpoint (history is always KEEP_LAST).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Reliability.
    pub reliability: Reliability,
    /// Durability.
    pub durability: Durability,
    /// KEEP_LAST depth.
    pub depth: u32,
}

impl Default for Qos {
    /// `rmw_qos_profile_default`: reliable, volatile, keep last 10.
    fn default() -> Self {
        Self {
            reliability: Reliability::Reliable,
            durability: Durability::Volatile,
            depth: 10,
        }
    }
}

impl Qos {
    /// The QoS field of a liveliness token, as rmw_zenoh_cpp writes it: values equal to
    /// `rmw_qos_profile_default`'s are left empty,
    /// `reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns`.
    pub fn token_field(&self) -> String {
        let reliability = match self.reliability {
            Reliability::Reliable => "",
            Reliability::BestEffort => "2",
        };
        let durability = match self.durability {
            Durability::Volatile => "",
            Durability::TransientLocal => "1",
        };
        format!("{reliability}:{durability}:,{}:,:,:,,", self.depth)
    }
}

/// The GID of one endpoint of a session: the first 16 bytes of SHA-256 over the session id
/// and the endpoint id (unique per endpoint, stable for the session's life).
pub fn gid(zid: &str, entity_id: u64) -> [u8; GID_BYTES] {
    let mut h = Sha256::new();
    h.update(zid.as_bytes());
    h.update(entity_id.to_le_bytes());
    let d = h.finalize();
    let mut g = [0u8; GID_BYTES];
    g.copy_from_slice(&d[..GID_BYTES]);
    g
}

/// The attachment of every message: sequence number (from 1), the publisher's source
/// timestamp (system clock nanoseconds) and GID, serialized with Zenoh's serializer as
/// rmw_zenoh_cpp does (`i64`, `i64`, a length-prefixed 16-byte array).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// The publisher's message count, from 1.
    pub sequence_number: i64,
    /// When it was published, system clock nanoseconds.
    pub source_timestamp: i64,
    /// The publisher's GID.
    pub source_gid: [u8; GID_BYTES],
}

/// An attachment that could not be read.
#[derive(Debug, Error, PartialEq, Eq)]
#[error(
    "the message's attachment is not rmw_zenoh's (sequence number, source timestamp, 16-byte GID)"
)]
pub struct BadAttachment;

impl Attachment {
    /// Serializes it.
    pub fn to_bytes(&self) -> ZBytes {
        let mut s = ZSerializer::new();
        s.serialize(self.sequence_number);
        s.serialize(self.source_timestamp);
        s.serialize(self.source_gid);
        s.finish()
    }

    /// Reads one; trailing bytes are refused.
    pub fn from_bytes(bytes: &ZBytes) -> Result<Self, BadAttachment> {
        let mut d = ZDeserializer::new(bytes);
        let sequence_number = d.deserialize::<i64>().map_err(|_| BadAttachment)?;
        let source_timestamp = d.deserialize::<i64>().map_err(|_| BadAttachment)?;
        let source_gid = d
            .deserialize::<[u8; GID_BYTES]>()
            .map_err(|_| BadAttachment)?;
        if !d.done() {
            return Err(BadAttachment);
        }
        Ok(Self {
            sequence_number,
            source_timestamp,
            source_gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_resolve_and_bad_ones_are_named() {
        let n = NodeName::new(3, "robot", "scv_stereo").unwrap();
        assert_eq!(n.namespace, "/robot");
        assert_eq!(
            n.resolve_topic("cam0/disparity").unwrap(),
            "/robot/cam0/disparity"
        );
        assert_eq!(n.resolve_topic("/abs/x").unwrap(), "/abs/x");
        let root = NodeName::new(0, "/", "scv").unwrap();
        assert_eq!(
            root.resolve_topic("cam0/disparity").unwrap(),
            "/cam0/disparity"
        );
        let e = NodeName::new(0, "/", "9lives").unwrap_err();
        assert!(e.to_string().contains("\"9lives\""), "{e}");
        assert!(root.resolve_topic("a//b").is_err());
        assert!(root.resolve_topic("a-b").is_err());
    }

    #[test]
    fn keys_and_tokens_have_rmw_zenoh_cpps_layout() {
        let n = NodeName::new(7, "/robot", "scv_stereo").unwrap();
        let hash = "RIHS01_00";
        assert_eq!(
            topic_key(7, "/robot/cam0/disparity", &msgs::DISPARITY_IMAGE, hash),
            "7/robot/cam0/disparity/stereo_msgs::msg::dds_::DisparityImage_/RIHS01_00"
        );
        assert_eq!(
            node_token(&n, "abc", 0),
            "@ros2_lv/7/abc/0/0/NN/%/%robot/scv_stereo"
        );
        let e = Endpoint {
            zid: "abc",
            node_id: 0,
            entity_id: 4,
            kind: EndpointKind::Publisher,
            topic: "/robot/cam0/disparity",
            type_def: &msgs::DISPARITY_IMAGE,
            type_hash: hash,
            qos: Qos::default(),
        };
        assert_eq!(
            endpoint_token(&n, &e),
            "@ros2_lv/7/abc/0/4/MP/%/%robot/scv_stereo/%robot%cam0%disparity/stereo_msgs::msg::dds_::DisparityImage_/RIHS01_00/::,10:,:,:,,"
        );
        let best_effort = Qos {
            reliability: Reliability::BestEffort,
            durability: Durability::Volatile,
            depth: 5,
        };
        assert_eq!(best_effort.token_field(), "2::,5:,:,:,,");
    }

    #[test]
    fn attachments_round_trip_and_have_rmw_zenohs_bytes() {
        let a = Attachment {
            sequence_number: 5,
            source_timestamp: 1_700_000_000_000_000_001,
            source_gid: gid("abc", 1),
        };
        let bytes = a.to_bytes();
        let raw = bytes.to_bytes();
        assert_eq!(raw.len(), 8 + 8 + 1 + 16);
        assert_eq!(&raw[..8], &5i64.to_le_bytes());
        assert_eq!(raw[16], 16, "the GID's length prefix");
        assert_eq!(Attachment::from_bytes(&bytes).unwrap(), a);
        assert_eq!(
            Attachment::from_bytes(&ZBytes::from(&raw[..20])),
            Err(BadAttachment)
        );
        let mut longer = raw.to_vec();
        longer.push(0);
        assert_eq!(
            Attachment::from_bytes(&ZBytes::from(longer)),
            Err(BadAttachment)
        );
        assert_ne!(gid("abc", 1), gid("abc", 2));
    }
}
