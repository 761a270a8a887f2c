// The generic table API: record your own measurements, derive results, read them back.
// Run: cargo run --release -- run scripts/example.rhai --set points=5
import "lib/stats" as stats;

let points = param("points", 4);
let noise_um = param("noise_um", 0.05);
units_expected(points);

// One unit of work per operating point: resumable with --resume.
let raw = table("readings", ["point", "t_s", "x_um"]);
let fits = table("fits", ["point", "velocity_um_s", "r2"]);
for p in 0..points {
    unit(`readings/point=${p}`, || {
        let r = rng(`readings/${p}`);        // independent seeded stream per point
        let v_true = 1.0 + p;                // µm/s
        let ts = [];
        let xs = [];
        for k in 0..20 {
            let t = k * 0.5;
            let x = v_true * t + r.normal(0.0, noise_um);
            raw.append(#{ point: p, t_s: t, x_um: x });
            ts.push(t);
            xs.push(x);
        }
        let fit = stats::linear_fit(ts, xs);
        fits.append(#{ point: p, velocity_um_s: fit.slope, r2: fit.r2 });
        fit.slope
    });
}
raw.save();
fits.save();

let back = load_table("fits");
print(`fitted ${back.len()} points; mean velocity ${back.mean("velocity_um_s")} µm/s`);
