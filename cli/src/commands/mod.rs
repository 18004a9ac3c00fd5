//! The commands of `geoloc`, one file each (`main.rs` holds the flags and the dispatch).

pub(crate) mod build_db;
pub(crate) mod check_map;
pub(crate) mod db_info;
pub(crate) mod demo;
pub(crate) mod export;
pub(crate) mod launch;
pub(crate) mod localize;
pub(crate) mod render;
