// Paper Figs. 7a, 8a, 9a, 10a–d: straight-line path crossing one obstacle (r_c = 18 µm,
// r_s = 20 µm), 10 trials. The path starts 5 µm beside the probe, which converges to it.
import "lib/common" as common;

let line = path(#{ kind: "line", start_um: [0, 5], end_um: [300, 5] });
let opts = common::options("obstacle_line", line);
opts.obstacles = [obstacle([150, 5], 18, 20)];
let results = trials(param("trials", 10), opts);
common::summarize("obstacle_line", results);
