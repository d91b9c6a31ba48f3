//! The built scene.
use crate::scene::model::SceneDesc;

#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("{0}")]
    Invalid(String),
}

#[derive(Debug)]
pub struct Scene {
    pub desc: SceneDesc,
}
