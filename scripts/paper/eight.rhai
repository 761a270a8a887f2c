// Paper Figs. 5–6: eight-shape path following at V_d = 3 µm/s, 10 trials from the same start.
//   cargo run --release -- run scripts/paper/eight.rhai [--set trials=10 --set speed_um_s=3]
import "lib/common" as common;

let eight = path(#{ kind: "eight", center_um: [0, 0], width_um: 300, height_um: 150 });
let results = trials(param("trials", 10), common::options("eight", eight));
common::summarize("eight", results);
