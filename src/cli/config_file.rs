//! `--config FILE`: a TOML or JSON file of flag values for any command that declares
//! `--config` (every `train` stage and `experiment paper`).
//!
//! The file's keys are the command's long flag names (`max-val-frames` or `max_val_frames`);
//! its values are what the flag would take: strings and numbers as they are, `true` for a
//! switch (`false` leaves it off), arrays joined with commas. The pairs are spliced into the
//! command line where `--config` stands, and clap treats a flag given twice as "last one
//! wins" (`args_override_self`), so flags written after `--config` override the file and
//! flags before it are overridden by it. One parser (clap's) validates both, so a typo in
//! the file is the same clear error as a typo on the command line, with the file named.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

/// Replace each `--config FILE` / `--config=FILE` in `args` by the flags the file holds
/// (keeping `--config FILE` itself so the command records which file it read).
pub fn expand(args: Vec<OsString>) -> anyhow::Result<(Vec<OsString>, Vec<PathBuf>)> {
    let mut out = Vec::with_capacity(args.len());
    let mut files = Vec::new();
    let mut it = args.into_iter();
    while let Some(a) = it.next() {
        let s = a.to_string_lossy().into_owned();
        let file = if s == "--config" {
            match it.next() {
                Some(f) => PathBuf::from(f),
                None => bail!("--config needs a FILE"),
            }
        } else if let Some(f) = s.strip_prefix("--config=") {
            PathBuf::from(f)
        } else {
            out.push(a);
            continue;
        };
        out.push("--config".into());
        out.push(file.clone().into_os_string());
        out.extend(flags_from_file(&file)?.into_iter().map(OsString::from));
        files.push(file);
    }
    Ok((out, files))
}

/// The `--flag value` words a config file stands for, in the file's key order.
pub fn flags_from_file(path: &Path) -> anyhow::Result<Vec<String>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read the config file", path.display()))?;
    let table: serde_json::Map<String, serde_json::Value> = if path.extension().is_some_and(|e| e == "json") {
        serde_json::from_str(&text).with_context(|| format!("{}: not a JSON object", path.display()))?
    } else {
        let t: toml::Table = toml::from_str(&text).with_context(|| format!("{}: not valid TOML", path.display()))?;
        serde_json::to_value(t)?.as_object().cloned().unwrap_or_default()
    };
    let mut words = Vec::new();
    for (key, value) in table {
        let flag = format!("--{}", key.replace('_', "-"));
        if key == "config" {
            bail!("{}: a config file cannot name another config file", path.display());
        }
        match value {
            serde_json::Value::Bool(true) => words.push(flag),
            serde_json::Value::Bool(false) | serde_json::Value::Null => {}
            serde_json::Value::String(s) => words.extend([flag, s]),
            serde_json::Value::Number(n) => words.extend([flag, n.to_string()]),
            serde_json::Value::Array(items) => {
                let parts: Vec<String> = items
                    .iter()
                    .map(|v| match v {
                        serde_json::Value::String(s) => Ok(s.clone()),
                        serde_json::Value::Number(n) => Ok(n.to_string()),
                        other => Err(anyhow::anyhow!("{}: key {key:?}: array items must be strings or numbers, got {other}", path.display())),
                    })
                    .collect::<anyhow::Result<_>>()?;
                words.extend([flag, parts.join(",")]);
            }
            serde_json::Value::Object(_) => bail!("{}: key {key:?}: nested tables are not flags", path.display()),
        }
    }
    Ok(words)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn toml_and_json_give_the_same_flags() {
        let d = tempfile::tempdir().unwrap();
        let t = write(d.path(), "a.toml", "epochs = 3\nlr = 0.0002\nquiet = true\nresume = false\nmax_val_frames = 24\nstages = [\"d1\", \"d2\"]\n");
        let j = write(d.path(), "a.json", r#"{"epochs": 3, "lr": 0.0002, "quiet": true, "resume": false, "max-val-frames": 24, "stages": ["d1","d2"]}"#);
        let want = ["--epochs", "3", "--lr", "0.0002", "--quiet", "--max-val-frames", "24", "--stages", "d1,d2"];
        let mut a = flags_from_file(&t).unwrap();
        let mut b = flags_from_file(&j).unwrap();
        // TOML tables are key-sorted; compare as sets of (flag, value) words.
        a.sort();
        b.sort();
        let mut w: Vec<String> = want.iter().map(|s| s.to_string()).collect();
        w.sort();
        assert_eq!(a, w);
        assert_eq!(b, w);
    }

    #[test]
    fn expand_splices_at_the_config_position() {
        let d = tempfile::tempdir().unwrap();
        let t = write(d.path(), "c.toml", "epochs = 3\n");
        let args: Vec<OsString> = ["surgscene", "train", "caption", "--epochs", "1", "--config", t.to_str().unwrap(), "--batch", "2"]
            .iter()
            .map(OsString::from)
            .collect();
        let (out, files) = expand(args).unwrap();
        let out: Vec<String> = out.iter().map(|s| s.to_string_lossy().into_owned()).collect();
        assert_eq!(files, vec![t.clone()]);
        assert_eq!(out, ["surgscene", "train", "caption", "--epochs", "1", "--config", t.to_str().unwrap(), "--epochs", "3", "--batch", "2"]);
    }

    #[test]
    fn bad_files_name_the_file_and_the_key() {
        let d = tempfile::tempdir().unwrap();
        let missing = d.path().join("nope.toml");
        assert!(format!("{:#}", flags_from_file(&missing).unwrap_err()).contains("nope.toml"));
        let bad = write(d.path(), "bad.toml", "epochs = [\n");
        assert!(format!("{:#}", flags_from_file(&bad).unwrap_err()).contains("bad.toml"));
        let nested = write(d.path(), "n.toml", "[model]\nd = 1\n");
        let e = format!("{:#}", flags_from_file(&nested).unwrap_err());
        assert!(e.contains("n.toml") && e.contains("model"), "{e}");
    }
}
