//! Benchmark harnesses run from the command line (`ascore bench ...`): they read peer-comparable inputs, time
//! the crate's own code and write rows that the scripts in `benches/` merge with the peers' results.

pub mod inference;
pub mod pnp;
