//! LTL specifications against the built-in games: each quick example's reach-avoid or safety
//! specification, written as an LTL formula over `[spec.labels]`, gives the same winning cells
//! (and the same verdict on the initial state) as the built-in game on the same abstraction.

use ddabs_common::config::Resolved;
use ddabs_coordinator::pipeline::run::run;
use std::path::Path;

fn example(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../examples")
            .join(name),
    )
    .unwrap()
}

/// The example with its `[spec]` rewritten as `kind = "ltl"`, `formula`, and its sets moved to
/// `[spec.labels]`.
fn as_ltl(text: &str, formula: &str) -> String {
    let mut out = String::new();
    let mut in_spec = false;
    for line in text.lines() {
        if line.starts_with('[') {
            in_spec = line.trim() == "[spec]";
        }
        let l = if !in_spec {
            line.to_string()
        } else if line.starts_with("kind") {
            format!("kind = \"ltl\"\nformula = \"{formula}\"")
        } else if let Some(rest) = ["target", "avoid", "safe"]
            .iter()
            .find_map(|k| line.strip_prefix(&format!("{k} =")).map(|r| (k, r)))
        {
            format!("labels.{} ={}", rest.0, rest.1)
        } else {
            line.to_string()
        };
        out.push_str(&l);
        out.push('\n');
    }
    out
}

fn examples_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples")
}

/// The winning cells of the specification of `text` (a configuration on the same grid as
/// `built_in`'s run) on `built_in`'s abstraction.
fn wins_on(built_in: &ddabs_coordinator::pipeline::report::RunOutput, text: &str) -> Vec<bool> {
    let r = ddabs_coordinator::pipeline::model::parse_in(text, &examples_dir())
        .unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert!(r.spec.ltl().is_some());
    ddabs_common::synthesis::solve_game(&r, &built_in.grid, &built_in.abstraction)
        .game
        .winning
}

#[test]
fn the_built_in_games_written_as_formulas_and_as_hoa_automata_win_the_same_cells() {
    // (example, formula, hand-written HOA automaton of examples/hoa/)
    let cases = [
        (
            "power3a3m-exact-quick.toml",
            "!avoid U (target & !avoid)",
            "hoa/reach-avoid.hoa",
        ),
        (
            "power3a3m-cover-quick.toml",
            "!avoid U (target & !avoid)",
            "hoa/reach-avoid.hoa",
        ),
        ("vanderpol-quick.toml", "G safe", "hoa/safety.hoa"),
        ("dcdc-scots-model-quick.toml", "G safe", "hoa/safety.hoa"),
    ];
    for (name, formula, hoa) in cases {
        let text = example(name);
        let built_in = run(&Resolved::parse(&text).unwrap(), &Default::default()).unwrap();
        let wins = built_in.game.winning.iter().filter(|&&w| w).count();
        assert!(
            wins > 0,
            "{name}: the built-in game wins nowhere, the test would prove little"
        );
        let ltl_text = as_ltl(&text, formula);
        assert_eq!(
            wins_on(&built_in, &ltl_text),
            built_in.game.winning,
            "{name}: {formula}"
        );
        let hoa_text = ltl_text.replace(
            &format!("formula = \"{formula}\""),
            &format!("automaton = \"{hoa}\""),
        );
        assert_eq!(
            wins_on(&built_in, &hoa_text),
            built_in.game.winning,
            "{name}: {hoa}"
        );
        // and the whole pipeline with the formula gives the same verdict on the initial state
        let ltl = run(&Resolved::parse(&ltl_text).unwrap(), &Default::default()).unwrap();
        assert_eq!(ltl.game.winning, built_in.game.winning);
        assert_eq!(
            ltl.summary.initial_state_winning, built_in.summary.initial_state_winning,
            "{name}"
        );
        println!("{name}: `{formula}` and {hoa} win the built-in game's {wins} cells");
    }
}

#[test]
fn reach_and_stay_written_as_a_formula_and_as_a_hoa_automaton_wins_the_same_cells() {
    let text = example("dcdc.toml");
    let built_in = run(&Resolved::parse(&text).unwrap(), &Default::default()).unwrap();
    let wins = built_in.game.winning.iter().filter(|&&w| w).count();
    assert!(wins > 1000, "{wins}");
    // dcdc.toml has no avoid set: give the formula one that meets no cell
    let ltl = as_ltl(&text, "F G target & G !avoid").replace(
        "labels.target =",
        "labels.avoid = [{ lo = [9.0, 9.0], hi = [9.5, 9.5] }]\nlabels.target =",
    );
    assert_eq!(
        wins_on(&built_in, &ltl),
        built_in.game.winning,
        "F G target & G !avoid"
    );
    let hoa = ltl.replace(
        "formula = \"F G target & G !avoid\"",
        "automaton = \"hoa/reach-and-stay.hoa\"",
    );
    assert_eq!(
        wins_on(&built_in, &hoa),
        built_in.game.winning,
        "hoa/reach-and-stay.hoa"
    );
    println!("dcdc.toml: F G target & G !avoid and hoa/reach-and-stay.hoa win the built-in game's {wins} cells");
}

#[test]
fn ltl_configuration_errors_name_the_line_and_column() {
    let base = example("vanderpol-quick.toml");
    let cases = [
        (
            "G (safe",
            "column 8: expected `)` to close the `(` at column 3",
        ),
        (
            "G safe & F home",
            "proposition `home` has no set in [spec.labels]",
        ),
        ("G (safe -> F safe)", "is not a conjunction of safe parts"),
    ];
    for (formula, want) in cases {
        let e = Resolved::parse(&as_ltl(&base, formula))
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{formula}: {e}");
        assert!(e.contains("line"), "{formula}: {e}");
    }
    // a label the formula does not use
    let text = as_ltl(&base, "G safe").replace(
        "labels.safe =",
        "labels.other = [{ lo = [0.0, 0.0], hi = [1.0, 1.0] }]\nlabels.safe =",
    );
    let e = Resolved::parse(&text).unwrap_err().to_string();
    assert!(
        e.contains("`spec.labels.other` is not a proposition of the formula"),
        "{e}"
    );
}

/// Runs the configuration `text` in this process; its initial state must win.
fn run_where_the_initial_state_wins(
    text: &str,
) -> (Resolved, ddabs_coordinator::pipeline::report::RunOutput) {
    let r = Resolved::parse(text).unwrap();
    let out = run(&r, &Default::default()).unwrap();
    assert_eq!(
        out.summary.initial_state_winning,
        Some(true),
        "{}",
        out.summary.result
    );
    (r, out)
}

#[test]
fn a_specification_with_memory_writes_controller_json_only() {
    let (r, out) = run_where_the_initial_state_wins(&example("dcdc-ltl.toml"));
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("ltl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // a stale controller.scs of an earlier run into the same folder goes
    std::fs::write(dir.join("controller.scs"), "stale").unwrap();
    ddabs_coordinator::pipeline::report::write_outputs(&r, &out, &dir).unwrap();
    assert!(!dir.join("controller.scs").exists());
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("controller.json")).unwrap())
            .unwrap();
    assert_eq!(c["needs_memory"], true);
    assert_eq!(c["automaton"]["states"], 4);
    let modes = c["modes"].as_array().unwrap();
    assert_eq!(modes.len(), 2, "{c}");
    // every listed input is allowed by the game's controller in that mode
    let n_u = r.input_grid.len();
    for m in modes {
        let q = m["state"].as_u64().unwrap() as usize;
        for cell in m["cells"].as_array().unwrap() {
            let c = cell[0].as_u64().unwrap() as usize;
            for u in cell[1].as_array().unwrap() {
                let u = u.as_u64().unwrap() as usize;
                assert!(u < n_u && out.game.controller.is_allowed(q, c, u));
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_patrol_in_ltl_wins_the_cells_of_the_built_in_recurrence_game() {
    let text = example("dcdc-patrol.toml");
    // the same sets as kind = "recurrence": targets a and b, avoid low
    let mut built_in = String::new();
    for line in text.lines() {
        let l = if line.starts_with("kind") {
            "kind = \"recurrence\"".to_string()
        } else if line.starts_with("formula") {
            continue;
        } else if let Some(rest) = line.strip_prefix("labels.a = ") {
            format!("targets = [{rest}, ")
        } else if let Some(rest) = line.strip_prefix("labels.b = ") {
            format!("{rest}]")
        } else if let Some(rest) = line.strip_prefix("labels.low = ") {
            format!("avoid = {rest}")
        } else {
            line.to_string()
        };
        built_in.push_str(&l);
        built_in.push('\n');
    }
    let built_in = built_in.replace(", \n", ", ");
    let r = Resolved::parse(&built_in).unwrap_or_else(|e| panic!("{e}\n{built_in}"));
    let rec = run(&r, &Default::default()).unwrap();
    let wins = rec.game.winning.iter().filter(|&&w| w).count();
    assert!(
        wins > 1000,
        "the built-in recurrence game wins {wins} cells"
    );
    assert_eq!(wins_on(&rec, &text), rec.game.winning, "the formula");
    let hoa = text.replace(
        "formula = \"G F a & G F b & G !low\"",
        "automaton = \"hoa/patrol.hoa\"",
    );
    assert_eq!(wins_on(&rec, &hoa), rec.game.winning, "hoa/patrol.hoa");
    // the example itself, through the whole pipeline
    let ltl = run(&Resolved::parse(&text).unwrap(), &Default::default()).unwrap();
    assert_eq!(ltl.game.winning, rec.game.winning);
    assert_eq!(
        ltl.summary.initial_state_winning,
        Some(true),
        "{}",
        ltl.summary.result
    );
    println!(
        "G F a & G F b & G !low and hoa/patrol.hoa win the built-in recurrence game's {wins} cells"
    );
}

/// examples/vehicle-ltl.toml, the whole example (710,000 cells under the covering guarantee):
/// the closed loop from (0, 1.2, 0) through the built-in vehicle, driven by the controller with
/// memory (its mode the automaton's state), visits `a`, then `b`, then the target, never meets
/// an obstacle, and every successor lies in the post the abstraction promised. The visits and
/// the obstacles are checked on the real states against the configuration's boxes, not through
/// the automaton.
#[test]
fn the_vehicle_visits_a_then_b_then_the_target_and_never_an_obstacle() {
    let (r, out) = run_where_the_initial_state_wins(&example("vehicle-ltl.toml"));
    let ltl = r.spec.ltl().unwrap();
    let (model, _, _) = ddabs_coordinator::pipeline::model::model_for(&r).unwrap();
    let sim = model.unwrap().sim;
    let w = vec![0.0; sim.info().dist_dim];
    let set = |name: &str| &ltl.labels[ltl.dfa.props.iter().position(|p| p == name).unwrap()];
    let (a, b, target, obstacle) = (set("a"), set("b"), set("target"), set("obstacle"));
    let (g, n_u) = (&out.grid, out.abstraction.n_u);
    let mut x = vec![0.0, 1.2, 0.0];
    let mut q = 0usize;
    // the step of the first visit to a, to b after it, and to the target after that
    let mut visits: Vec<usize> = Vec::new();
    for s in 0..800 {
        assert!(!obstacle.contains(&x), "step {s}: {x:?} is in an obstacle");
        let order = [a, b, target];
        if order.get(visits.len()).is_some_and(|set| set.contains(&x)) {
            visits.push(s);
        }
        let c = g
            .cell_of(&x)
            .unwrap_or_else(|| panic!("step {s}: {x:?} left the domain"));
        let ins = out.game.controller.inputs(q, c);
        assert!(
            !ins.is_empty(),
            "step {s}: no input in automaton state {q} at {x:?}"
        );
        let u = ins[0];
        let mut y = vec![0.0; 3];
        sim.simulate(&x, &r.input_grid.center_vec(u), &w, &mut y)
            .unwrap();
        let p = c * n_u + u;
        for k in 0..3 {
            let (cc, rr) = (
                out.bounds.in_memory().unwrap().center[p * 3 + k],
                out.bounds.in_memory().unwrap().radius[p * 3 + k],
            );
            assert!(
                (y[k] - cc).abs() <= rr,
                "step {s}: successor {y:?} outside the post (coordinate {k})"
            );
        }
        q = ltl.dfa.step(q, ltl.letter(&x));
        x = y;
    }
    assert_eq!(visits.len(), 3, "visited {visits:?} of a, b, target");
    println!(
        "vehicle-ltl: a at step {}, b at {}, the target at {}",
        visits[0], visits[1], visits[2]
    );
}
