//! kubm's criterion benchmarks, one binary with a module per area; pick one
//! with a filter, e.g. `cargo bench --bench suite -- plan_100_steps`.

mod monitor;
mod open;
mod plan;
mod recording;
mod sim;
mod viewer;

criterion::criterion_main!(
    sim::benches,
    recording::benches,
    plan::benches,
    monitor::benches,
    viewer::benches,
    open::benches,
);
