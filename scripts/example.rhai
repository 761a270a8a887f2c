// Drive each axis of the simulated ISIR-robotex stage both ways and record the trajectories.
//   cargo run --release -- run scripts/example.rhai [--set amplitude_v=60 --set frequency_hz=10]
// Tables: `trajectory` (t_s, axis, x_um, amplitude_v, frequency_hz, direction) and
// `velocities` (axis, direction, amplitude_v, frequency_hz, velocity_um_s, r2), the velocity
// being the slope of x(t) over the drive.
import "lib/stats" as stats;

let amplitude_v = param("amplitude_v", 90.0);
let frequency_hz = param("frequency_hz", 20.0);
let duration_s = param("duration_s", 2.0);

let velocities = table("velocities", ["axis", "direction", "amplitude_v", "frequency_hz", "velocity_um_s", "r2"]);
units_expected(4);

for axis in ["x", "y"] {
    for direction in ["forward", "backward"] {
        let key = `drive/${axis}/${direction}`;
        unit(key, || {
            // Each unit builds its own stage (seeded by the run seed and the key), so a resumed
            // run that skips completed units draws exactly the same numbers.
            let s = stage(#{ stream: key });
            let first = table("trajectory").len();
            s.drive(axis, #{ amplitude_v: amplitude_v, frequency_hz: frequency_hz,
                             direction: direction, duration_s: duration_s, log_period_s: 0.01 });
            s.stop(axis);
            let t = table("trajectory").column("t_s");
            let x = table("trajectory").column("x_um");
            let fit = stats::linear_fit(t.extract(first), x.extract(first));
            velocities.append(#{ axis: axis, direction: direction, amplitude_v: amplitude_v,
                                 frequency_hz: frequency_hz, velocity_um_s: fit.slope, r2: fit.r2 });
            print(`${axis} ${direction}: ${fit.slope} µm/s`);
            fit.slope
        });
    }
}
