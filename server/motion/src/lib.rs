//! Motion references: the built-in procedural program, and importers of human mocap and of
//! robot-space (G1) motion; retargeting of human motion onto the G1 ([`retarget`]) and the
//! motion library format with its cache key ([`library`]). No I/O: sources hand in text or
//! bytes plus a source name that every error message starts with.
//!
//! Every human importer returns a [`HumanMotion`] in one world convention: **metres, Z up,
//! X forward, Y left** (right-handed). The rest pose (identity local rotations) also stands
//! upright facing +X, whatever the source's own convention; each importer documents its frame
//! change. Position-only sources give a [`HumanPositions`], which a `HumanMotion` also converts
//! into (forward kinematics); retargeting consumes positions plus the [`CanonicalMap`].
//!
//! | format | entry points | module |
//! |---|---|---|
//! | CMU ASF/AMC | [`parse_asf`], [`parse_amc`] | [`import::cmu`] |
//! | BVH | [`parse_bvh`] | [`import::bvh`] |
//! | DeepMimic JSON | [`parse_deepmimic_character`], [`parse_deepmimic_motion`] | [`import::deepmimic`] |
//! | SMPL-24 / AMASS / HybrIK `.npz` | [`parse_smpl_npz`], [`parse_amass_npz`], [`parse_hybrik_npz`] | [`import::smpl`] |
//! | G1 robot space (LAFAN1-G1 CSV, BeyondMimic-style `.npz`) | [`parse_g1_csv`], [`parse_g1_npz`] | [`import::g1`] |

pub mod builtin;
pub mod canon;
mod error;
pub mod human;
pub mod import;
pub mod labels;
pub mod player;
pub mod shaper;
pub mod library;
pub mod live_pose;
pub mod retarget;
pub mod robot;
pub mod rot;
pub mod vr;

#[cfg(test)]
mod test_support;

pub use builtin::{BUILTIN_MOTIONS_TOML, BuiltinProgram};
pub use canon::{Canon, CanonicalMap};
pub use error::MotionError;
pub use human::{HumanFrame, HumanMotion, HumanPositions, SkelJoint, Skeleton, SourceFormat};
pub use import::bvh::{BvhImport, BvhOptions, LengthUnit, UpAxis, parse_bvh};
pub use import::cmu::{Asf, AsfUnits, CMU_FPS, parse_amc, parse_asf};
pub use import::deepmimic::{DeepMimicCharacter, parse_deepmimic_character, parse_deepmimic_motion};
pub use import::g1::{LAFAN1_G1_FPS, parse_g1_csv, parse_g1_npz};
pub use import::smpl::{SmplFrame, SmplImport, SmplOptions, parse_amass_npz, parse_hybrik_npz, parse_smpl_npz};
pub use labels::{ClipMeta, Label, label_from_metadata, parse_cmu_clips_csv};
pub use library::{CacheKey, LIBRARY_FORMAT_VERSION, LibraryError, cache_key};
pub use retarget::{
    ClipInfo, ClipMetrics, RETARGET_VERSION, RefFrame, RetargetConfig, RetargetError, RetargetedClip, Retargeter,
    RobotModel, Scaling, retarget_clip,
};
pub use robot::{EXBODY2_FROM_G1, G1_JOINTS, G1_NUM_JOINTS, RobotMotion};
