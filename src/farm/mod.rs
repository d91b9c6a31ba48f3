//! The render farm (issue 3).
