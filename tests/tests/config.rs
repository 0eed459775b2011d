//! One source of truth for configuration: `freepush-server config` and
//! `freepush config` print the same complete configuration for the same
//! partial input, and the README's configuration table shows exactly those
//! defaults, field by field.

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

/// `(field, default)` of every row of the README's configuration table.
fn readme_table() -> Vec<(String, String)> {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
        .expect("README.md");
    let start = readme
        .find("### Configuration `C`")
        .expect("the README has a configuration section");
    readme[start..]
        .lines()
        .skip_while(|l| !l.starts_with("| field"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            (
                cells[1].trim_matches('`').to_string(),
                cells[2].trim_matches('`').to_string(),
            )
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

#[test]
fn readme_table_shows_the_effective_defaults() {
    let (code, text, err) = effective(&server_binary(), "{}");
    assert_eq!(code, 0, "{err}");
    let mut defaults = Vec::new();
    leaves("", &serde_json::from_str(&text).unwrap(), &mut defaults);
    let table = readme_table();
    assert!(!table.is_empty(), "no table rows found");
    for (field, value) in &defaults {
        let row = table
            .iter()
            .find(|(f, _)| f == field)
            .unwrap_or_else(|| panic!("README table has no row for `{field}`"));
        let documented: Value = serde_json::from_str(&row.1)
            .unwrap_or_else(|_| panic!("`{field}`: README default `{}` is not JSON", row.1));
        assert_eq!(&documented, value, "`{field}`: README says {}", row.1);
    }
    for (field, _) in &table {
        assert!(
            defaults.iter().any(|(f, _)| f == field),
            "README documents `{field}`, which the configuration does not have"
        );
    }
}
