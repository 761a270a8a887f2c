// The whole paper reproduction into one run folder:
//   cargo run --release -- run scripts/paper/all.rhai [--set trials=10 --set speed_um_s=3]
// Each import runs that experiment once (characterize first: the trials use its maps).
import "characterize" as characterize;
import "eight" as eight;
import "obstacle_line" as obstacle_line;
import "obstacle_sine" as obstacle_sine;
import "step" as step;
import "overlapping" as overlapping;
print("paper reproduction complete: tables steps, trace, trials, sweep, map_* in " + run_dir());
