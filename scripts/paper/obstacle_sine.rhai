// Paper Figs. 7b, 8b, 9b, 10e–h: sinusoidal path crossing one obstacle (r_c = 18 µm,
// r_s = 20 µm), 10 trials.
import "lib/common" as common;

let sine = path(#{ kind: "sinusoid", start_um: [0, 5], length_um: 300, amplitude_um: 30, wavelength_um: 200 });
let centre = sine.point_at(sine.length_um() / 2.0);
let opts = common::options("obstacle_sine", sine);
opts.obstacles = [obstacle(centre, 18, 20)];
let results = trials(param("trials", 10), opts);
common::summarize("obstacle_sine", results);
