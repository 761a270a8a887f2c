// Robustness campaign (issue 13; docs/mpc.md "Robustness campaign"): n randomized trials over
// the documented envelope, physics stage and simulated SEM feedback, 1–3 obstacles near the
// path (overlapping allowed). Every drawn parameter lands in table `scenarios`; the exact
// clearance along the true trajectory in `clearance`.
//
//   nanompc run scripts/robustness/obstacles.rhai                 # 1000 trials
//   nanompc run scripts/robustness/obstacles.rhai --set n=200
//   nanompc run scripts/robustness/obstacles.rhai --set only=17   # trial 17 alone, same result
//
// Envelope (each drawn uniformly per trial from the trial's own stream):
//   path        line, sinusoid, polyline or smooth through 3–5 random points, 100–250 µm
//   V_d         1–6 µm/s
//   obstacles   1–3, centre at 25–85 % of the path, offset |d| ≤ r_s from it, r_c 10–20 µm,
//               r_s = r_c + 2–5 µm; start and end stay outside every safety disc
//   sensor      simulated SEM, scan mode 1 or 2, localization noise + 0–0.3 µm, extra latency
//               0–½ frame (the SEM's own: tip line → frame end, so ≤ 1 frame in all), frame
//               loss 0–10 %
//   plant       piezo gain ×0.8–1.2 per axis and direction, step variation 0–5 %, drift σ 0–5 nm/s
//   map         the shipped map, biased by ×(1 ± map_error) per axis and direction (default 0)

let n = param("n", 1000);
let only = param("only", -1);
let map_error = param("map_error", 0.0);
let sensor = param("sensor", "sem");
let name = param("experiment", "robustness");

fn random_path(rng) {
    let kind = rng.choice(["line", "sinusoid", "polyline", "smooth"]);
    let length = rng.uniform(100.0, 250.0);
    let heading = rng.uniform(0.0, 6.283185307179586);
    if kind == "line" {
        return path(#{ kind: "line", start_um: [0, 0],
                       end_um: [length * heading.cos(), length * heading.sin()] });
    }
    if kind == "sinusoid" {
        return path(#{ kind: "sinusoid", start_um: [0, 0], length_um: length,
                       amplitude_um: rng.uniform(5.0, 25.0), wavelength_um: rng.uniform(80.0, 200.0) });
    }
    let k = rng.int(2, 4);
    let pts = [[0.0, 0.0]];
    let p = [0.0, 0.0];
    for j in 0..k {
        heading += rng.uniform(-1.0, 1.0);
        let step = length / k;
        p = [p[0] + step * heading.cos(), p[1] + step * heading.sin()];
        pts.push(p);
    }
    path_points(pts, kind == "smooth")
}

fn random_obstacles(rng, line) {
    let count = rng.int(1, 3);
    let out = [];
    let tries = 0;
    let start = line.point_at(0.0);
    let end = line.point_at(line.length_um());
    while out.len() < count && tries < 50 {
        tries += 1;
        let r_c = rng.uniform(10.0, 20.0);
        let r_s = r_c + rng.uniform(2.0, 5.0);
        let s = line.length_um() * rng.uniform(0.25, 0.85);
        let a = line.point_at(s);
        let b = line.point_at(s + 1.0);
        let t = [b[0] - a[0], b[1] - a[1]];
        let norm = (t[0] * t[0] + t[1] * t[1]).sqrt();
        let d = rng.uniform(-r_s, r_s);
        let c = [a[0] - d * t[1] / norm, a[1] + d * t[0] / norm];
        let ds = ((c[0] - start[0]) ** 2 + (c[1] - start[1]) ** 2).sqrt();
        let de = ((c[0] - end[0]) ** 2 + (c[1] - end[1]) ** 2).sqrt();
        if ds > r_s + 10.0 && de > r_s + 10.0 {
            out.push(obstacle(c, r_c, r_s));
        }
    }
    out
}

let results = campaign(name, if only >= 0 { [only] } else { n }, |i, rng| {
    let line = random_path(rng);
    let mode = rng.int(1, 2);
    let frame_s = if mode == 1 { 1.3 } else { 2.4 };
    let gains = [rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2)];
    let bias = [1.0, 1.0, 1.0, 1.0];
    if map_error > 0.0 {
        bias = [rng.uniform(1.0 - map_error, 1.0 + map_error), rng.uniform(1.0 - map_error, 1.0 + map_error),
                rng.uniform(1.0 - map_error, 1.0 + map_error), rng.uniform(1.0 - map_error, 1.0 + map_error)];
    }
    let opts = #{
        path: line,
        obstacles: random_obstacles(rng, line),
        controller: #{ desired_speed_um_s: rng.uniform(1.0, 6.0) },
        sensor: sensor,
        loss_probability: rng.uniform(0.0, 0.1),
        plant_gain_scale: gains,
        step_variation_rel: rng.uniform(0.0, 0.05),
        drift_rate_sigma_nm_s: rng.uniform(0.0, 5.0),
        map_scale: bias,
    };
    if sensor == "sem" {
        opts.scan_mode = mode;
        opts.extra_noise_um = rng.uniform(0.0, 0.3);
        opts.extra_latency_s = rng.uniform(0.0, 0.5 * frame_s);
    } else {
        opts.interval_s = frame_s;
        opts.noise_um = rng.uniform(0.0, 0.3);
        opts.latency_s = rng.uniform(0.0, frame_s);
    }
    opts
});

// In a shard (nanompc run --shard I/N) the other shards' trials return (): count what ran here.
let done = 0; let ran = 0; let unsafe = 0; let collisions = 0;
for r in results {
    if type_of(r) == "()" { continue; }
    ran += 1;
    if r.outcome == "completed" { done += 1; }
    if r.outcome == "collision" { collisions += 1; }
    if r.min_margin_um < 0.0 { unsafe += 1; }
}
print(`${name}: ${done}/${ran} completed, ${unsafe} with true rho < r_s, ${collisions} collisions`);
