//! Fixed workload of the stick-slip simulator for instruction-count profiles (callgrind, `perf
//! stat`), which stay comparable on a loaded machine where wall times do not:
//!
//! ```text
//! cargo build --release --example plant_speed
//! valgrind --tool=callgrind target/release/examples/plant_speed 20 2
//! ```
//!
//! Arguments: drive frequency [Hz] (default 20) and simulated seconds (default 2). One axis (Y,
//! default platform with its realism) at 90 V forward, position read every 1 ms, as in
//! `benches/plant.rs`. Prints the sum of the read positions (a checksum: the same build and
//! arguments always print the same value) and the committed step counts.

use nanompc::axis::{Axis, Direction};
use nanompc::plant::{AxisSimulator, Drive, Integrator, PlatformParams};

fn main() {
    let mut args = std::env::args().skip(1);
    let f_hz: f64 = args
        .next()
        .map_or(20.0, |a| a.parse().expect("frequency [Hz]"));
    let sim_s: f64 = args
        .next()
        .map_or(2.0, |a| a.parse().expect("simulated seconds"));
    let p = PlatformParams::default_platform();
    let mut sim = AxisSimulator::new(&p, Axis::Y, 1, Integrator::EventDriven);
    let drive = Drive::new(90.0, f_hz, Direction::Forward, p.max_frequency_hz).expect("drive");
    sim.set_drive(drive, 0.0).expect("drive");
    let n = (sim_s * 1000.0).round() as usize;
    let mut sum = 0.0;
    let t0 = std::time::Instant::now();
    for k in 1..=n {
        let t = k as f64 * 1e-3;
        sim.advance_to(t);
        sum += sim.position_um(t);
    }
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{f_hz} Hz, {sim_s} s simulated: checksum {sum:.12e}, {} steps ({} sliding), {:.0}x real time",
        sim.step_count(),
        sim.slide_step_count(),
        sim_s / wall
    );
}
