//! Scene validation shared by every front end.
