//! End-to-end tests of the database builder and the `geoloc` command (one test binary).

mod bad_input;
mod build_db;
mod check_map;
mod cli;
mod db_safety;
mod export;
mod fuzz;
mod jetson;
mod kubernetes;
mod localize;
mod maps;
mod mavlink;
mod models;
mod pipeline;
mod px4_ekf2;
mod report;
mod retrieval;
mod runtime;
mod security;
mod slurm;
mod soak;
mod trust;
mod uncertainty;
mod view;
