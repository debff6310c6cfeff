//! See src/lib.rs for the layout.
