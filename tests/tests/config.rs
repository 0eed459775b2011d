//! One source of truth for configuration: `freepush-server config` and
//! `freepush config` print the same complete configuration for the same
//! partial input, and `docs/configuration.md` shows exactly their defaults
//! and the ranges they enforce, field by field.

use std::io::Write;
use std::process::{Command, Stdio};

use freepush_e2e::{cli_binary, server_binary};
use serde_json::Value;

fn effective(binary: &std::path::Path, input: &str) -> (i32, String, String) {
    let mut child = Command::new(binary)
        .arg("config")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the binary");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

#[test]
fn server_and_client_print_the_same_effective_configuration() {
    for input in [
        "{}",
        "",
        r#"{"mpc": {"horizon": 30, "hessian": "limited_memory"}, "object": {"mass": 2.5, "friction_model": "isotropic"}}"#,
        r#"{"robot": {"v_max": 0.5}, "mpc": {"min_push_force": 0.2, "q": [1, 1, 0.5]}}"#,
    ] {
        let (code_s, server, err_s) = effective(&server_binary(), input);
        let (code_c, client, err_c) = effective(&cli_binary(), input);
        assert_eq!((code_s, code_c), (0, 0), "{input}: {err_s} / {err_c}");
        assert_eq!(server, client, "{input}");
        let v: Value = serde_json::from_str(&server).unwrap();
        assert!(v["mpc"]["horizon"].is_u64(), "{server}");
        assert!(v["mpc"]["tol"].is_f64(), "{server}");
    }
    let (_, partial, _) = effective(&server_binary(), r#"{"mpc": {"horizon": 30}}"#);
    let v: Value = serde_json::from_str(&partial).unwrap();
    assert_eq!(v["mpc"]["horizon"], 30);
}

#[test]
fn bad_configurations_are_refused_alike_naming_the_field() {
    for (input, field) in [
        (r#"{"mpc": {"horizon": 1}}"#, "mpc.horizon"),
        (r#"{"mpc": {"hessian": "bfgs"}}"#, "mpc.hessian"),
        (r#"{"object": {"mas": 1}}"#, "object.mas"),
        (r#"{"mpc": {"deadline_ms": 1e30}}"#, "mpc.deadline_ms"),
    ] {
        for binary in [server_binary(), cli_binary()] {
            let (code, out, err) = effective(&binary, input);
            assert_eq!(code, 2, "{input}: {out} {err}");
            assert!(err.contains(field), "{input}: {err}");
            assert_eq!(err.trim().lines().count(), 1, "{err}");
        }
    }
}

/// One row of `docs/configuration.md`'s settings table.
struct Row {
    field: String,
    default: String,
    range: String,
}

/// The rows of the settings table of `docs/configuration.md`.
fn documented_rows() -> Vec<Row> {
    let page = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/configuration.md"
    ))
    .expect("docs/configuration.md");
    let start = page
        .find("## Settings")
        .expect("docs/configuration.md has a Settings section");
    page[start..]
        .lines()
        .skip_while(|l| !l.starts_with("| field"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            // `\|` inside a cell (an enumeration) is not a column border.
            let l = l.replace("\\|", "\u{1}");
            let cells: Vec<String> = l
                .split('|')
                .map(|c| c.trim().replace('\u{1}', "|"))
                .collect();
            Row {
                field: cells[1].trim_matches('`').to_string(),
                default: cells[2].trim_matches('`').to_string(),
                range: cells[3].trim_matches('`').to_string(),
            }
        })
        .collect()
}

fn leaves(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Object(m) => {
            for (k, v) in m {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&p, v, out);
            }
        }
        _ => out.push((prefix.to_string(), v.clone())),
    }
}

fn defaults() -> Vec<(String, Value)> {
    let (code, text, err) = effective(&server_binary(), "{}");
    assert_eq!(code, 0, "{err}");
    let mut out = Vec::new();
    leaves("", &serde_json::from_str(&text).unwrap(), &mut out);
    out
}

#[test]
fn the_configuration_page_shows_the_effective_defaults() {
    let defaults = defaults();
    let table = documented_rows();
    assert!(!table.is_empty(), "no table rows found");
    for (field, value) in &defaults {
        let row = table
            .iter()
            .find(|r| &r.field == field)
            .unwrap_or_else(|| panic!("docs/configuration.md has no row for `{field}`"));
        let documented: Value = serde_json::from_str(&row.default).unwrap_or_else(|_| {
            panic!(
                "`{field}`: documented default `{}` is not JSON",
                row.default
            )
        });
        assert_eq!(
            &documented, value,
            "`{field}`: the page says {}",
            row.default
        );
    }
    for row in &table {
        assert!(
            defaults.iter().any(|(f, _)| f == &row.field),
            "docs/configuration.md documents `{}`, which the configuration does not have",
            row.field
        );
    }
}

/// A JSON configuration that sets `field` (dotted) to `value`.
fn setting(field: &str, value: Value) -> String {
    let mut v = value;
    for part in field.rsplit('.') {
        let mut m = serde_json::Map::new();
        m.insert(part.to_string(), v);
        v = Value::Object(m);
    }
    v.to_string()
}

/// A bound of a documented range: a number, or another field's default
/// (optionally divided, `object.width/2`).
fn bound(text: &str, defaults: &[(String, Value)]) -> f64 {
    let text = text.trim();
    if let Ok(x) = text.parse::<f64>() {
        return x;
    }
    let (name, divisor) = match text.split_once('/') {
        Some((n, d)) => (n, d.parse::<f64>().expect("a numeric divisor")),
        None => (text, 1.0),
    };
    let value = defaults
        .iter()
        .find(|(f, _)| f == name)
        .unwrap_or_else(|| panic!("range bound `{text}` names no field"))
        .1
        .as_f64()
        .unwrap_or_else(|| panic!("range bound `{text}` is not numeric"));
    value / divisor
}

/// Settings that another field's range depends on, relaxed while that
/// field is probed: `object.width` at 0.01 m needs `mpc.d_margin` below
/// 0.005 m (`mpc.d_margin < object.width / 2`), `adaptation.window` at 2
/// needs `adaptation.min_samples` at most 2.
fn context(field: &str) -> Value {
    match field {
        "object.width" => serde_json::json!({"mpc": {"d_margin": 0.0}}),
        "adaptation.window" => serde_json::json!({"adaptation": {"min_samples": 1}}),
        _ => serde_json::json!({}),
    }
}

fn merge(into: &mut Value, from: Value) {
    match (into, from) {
        (Value::Object(a), Value::Object(b)) => {
            for (k, v) in b {
                merge(a.entry(k).or_insert(Value::Null), v);
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Whether `freepush-server config` accepts `field = value`; a refusal
/// must name the field.
fn accepts(field: &str, value: Value) -> bool {
    let mut input: Value = serde_json::from_str(&setting(field, value)).unwrap();
    merge(&mut input, context(field));
    let input = input.to_string();
    let (code, _, err) = effective(&server_binary(), &input);
    if code != 0 {
        assert!(
            err.contains(field),
            "{input} refused without naming it: {err}"
        );
    }
    code == 0
}

/// Each documented range is the one the binary enforces: its bounds (and
/// each word of an enumeration) are accepted; values just beyond them,
/// and excluded bounds, are refused naming the field.
#[test]
fn the_configuration_page_shows_the_enforced_ranges() {
    let defaults = defaults();
    let mut probed = 0;
    for row in documented_rows() {
        let default = &defaults
            .iter()
            .find(|(f, _)| f == &row.field)
            .unwrap_or_else(|| panic!("no default for `{}`", row.field))
            .1;
        let mut range = row.range.trim();
        if let Some(rest) = range.strip_prefix("null or ") {
            assert!(accepts(&row.field, Value::Null), "`{}`: null", row.field);
            range = rest;
        }
        if range == "true | false" {
            for b in [true, false] {
                assert!(accepts(&row.field, Value::Bool(b)), "`{}`: {b}", row.field);
            }
            assert!(!accepts(&row.field, Value::from(1)), "`{}`: 1", row.field);
            probed += 1;
            continue;
        }
        if range.starts_with('"') {
            for word in range.split('|') {
                let word = word.trim().trim_matches('"');
                assert!(
                    accepts(&row.field, Value::from(word)),
                    "`{}`: \"{word}\" is documented but refused",
                    row.field
                );
            }
            assert!(
                !accepts(&row.field, Value::from("nonsense")),
                "`{}`",
                row.field
            );
            probed += 1;
            continue;
        }
        let each = range.strip_prefix("each in ");
        let range = each.unwrap_or(range);
        let (lo_open, hi_open) = (range.starts_with('('), range.ends_with(')'));
        let inner = &range[1..range.len() - 1];
        let (lo, hi) = inner
            .split_once(", ")
            .unwrap_or_else(|| panic!("`{}`: range `{range}` is not `[a, b]`", row.field));
        let (lo, hi) = (bound(lo, &defaults), bound(hi, &defaults));
        let integer = default.is_u64() || default.as_array().is_some_and(|a| a[0].is_u64());
        let value = |x: f64| -> Value {
            let x = if integer {
                Value::from(x as i64)
            } else {
                Value::from(x)
            };
            match (each, default.as_array()) {
                (Some(_), Some(a)) => Value::Array(vec![x; a.len()]),
                _ => x,
            }
        };
        let step = |x: f64| {
            if integer {
                1.0
            } else {
                (x.abs() * 1e-3).max(1e-9)
            }
        };
        let (f, r) = (&row.field, &row.range);
        assert_eq!(
            accepts(f, value(lo)),
            !lo_open,
            "`{f}` at its lower bound {lo} ({r})"
        );
        assert_eq!(
            accepts(f, value(hi)),
            !hi_open,
            "`{f}` at its upper bound {hi} ({r})"
        );
        assert!(!accepts(f, value(lo - step(lo))), "`{f}` below {lo} ({r})");
        assert!(!accepts(f, value(hi + step(hi))), "`{f}` above {hi} ({r})");
        // (Just above an excluded lower bound is not probed: `robot.v_max`
        // there would be refused for `mpc.route_speed`'s sake.)
        if hi_open {
            assert!(
                accepts(f, value(hi - step(hi))),
                "`{f}` just below {hi} ({r})"
            );
        }
        probed += 1;
    }
    assert!(probed > 40, "only {probed} ranges probed");
}
