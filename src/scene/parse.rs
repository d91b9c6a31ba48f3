//! The `.obj`-extended scene parser.
