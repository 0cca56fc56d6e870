//! Zenoh key expressions, all under one configurable prefix (default `exbody`).
//!
//! | key | direction | message |
//! |---|---|---|
//! | `<prefix>/motion/<source>` | source → server | [`crate::MotionFrame`] |
//! | `<prefix>/human/<source>` | source → server | [`crate::HumanPoseFrame`], retargeted in the server |
//! | `<prefix>/cmd_vel/<source>` | source → server | [`crate::VelocityCommand`] |
//! | `<prefix>/vr/<source>` | source → server | [`crate::VrPoseFrame`], turned into a whole-body reference in the server |
//! | `<prefix>/health/<source>` | source → server, viewers | [`crate::SourceHealth`], about 1 Hz |
//! | `<prefix>/control` | viewer → server | [`crate::Control`] |
//! | `<prefix>/twin/state` | server → viewer | [`crate::TwinState`], every tick |
//! | `<prefix>/session/info` | server → viewer | [`crate::SessionInfo`], on change and at 1 Hz; also answered as a query |

/// Default key prefix.
pub const DEFAULT_PREFIX: &str = "exbody";

/// The key expressions of one server, derived from its prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    pub prefix: String,
}

impl Keys {
    pub fn new(prefix: impl Into<String>) -> Self {
        Self { prefix: prefix.into().trim_end_matches('/').to_owned() }
    }
    /// Motion frames from the named source.
    pub fn motion(&self, source: &str) -> String {
        format!("{}/motion/{source}", self.prefix)
    }
    /// Subscription to the motion frames of every source.
    pub fn motion_all(&self) -> String {
        format!("{}/motion/*", self.prefix)
    }
    /// Human pose frames from the named source.
    pub fn human(&self, source: &str) -> String {
        format!("{}/human/{source}", self.prefix)
    }
    pub fn human_all(&self) -> String {
        format!("{}/human/*", self.prefix)
    }
    pub fn cmd_vel(&self, source: &str) -> String {
        format!("{}/cmd_vel/{source}", self.prefix)
    }
    pub fn cmd_vel_all(&self) -> String {
        format!("{}/cmd_vel/*", self.prefix)
    }
    /// VR headset frames from the named source.
    pub fn vr(&self, source: &str) -> String {
        format!("{}/vr/{source}", self.prefix)
    }
    pub fn vr_all(&self) -> String {
        format!("{}/vr/*", self.prefix)
    }
    /// Health reports of the named source.
    pub fn health(&self, source: &str) -> String {
        format!("{}/health/{source}", self.prefix)
    }
    pub fn health_all(&self) -> String {
        format!("{}/health/*", self.prefix)
    }
    pub fn control(&self) -> String {
        format!("{}/control", self.prefix)
    }
    pub fn twin_state(&self) -> String {
        format!("{}/twin/state", self.prefix)
    }
    /// The twin's and the reference's link poses ([`crate::LinkPoses`]).
    pub fn twin_links(&self) -> String {
        format!("{}/twin/links", self.prefix)
    }
    pub fn session_info(&self) -> String {
        format!("{}/session/info", self.prefix)
    }
    /// The source name from a motion or cmd_vel key (`<prefix>/motion/<source>`).
    pub fn source_of<'a>(&self, key: &'a str) -> Option<&'a str> {
        let rest = key.strip_prefix(self.prefix.as_str())?.strip_prefix('/')?;
        let (_, source) = rest.split_once('/')?;
        (!source.is_empty() && !source.contains('/')).then_some(source)
    }
}

impl Default for Keys {
    fn default() -> Self {
        Self::new(DEFAULT_PREFIX)
    }
}
