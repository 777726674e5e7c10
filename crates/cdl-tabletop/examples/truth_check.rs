//! Runs the interventional check of the ground truth and prints, per effect, the causes seen and
//! the structural edges never seen. `cargo run --release -p cdl-tabletop --example truth_check [samples]`

use std::time::Instant;

use cdl_tabletop::layout::{NUM_VARIABLES, VARIABLE_NAMES};
use cdl_tabletop::truth::{CheckSettings, check};

fn main() {
    let samples = std::env::args()
        .nth(1)
        .map_or(20_000, |a| a.parse().expect("a number"));
    let settings = CheckSettings {
        samples,
        ..CheckSettings::default()
    };
    let start = Instant::now();
    let result = check(&settings, None).expect("valid settings");
    println!(
        "{samples} base states, {:.1} s",
        start.elapsed().as_secs_f64()
    );
    let name = |i: usize| {
        if i == NUM_VARIABLES {
            "action"
        } else {
            VARIABLE_NAMES[i]
        }
    };
    for (j, i) in result.unseen_structural() {
        println!("structural, never seen: {} -> {}", name(i), name(j));
    }
    for (j, i) in result.seen_outside() {
        let n = result.seen[j * (NUM_VARIABLES + 1) + i];
        println!(
            "seen outside the structural graph: {} -> {} ({n} times)",
            name(i),
            name(j)
        );
    }
}
