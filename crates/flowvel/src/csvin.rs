//! A small CSV reader addressed by header names, for the tools' stdin/file
//! inputs. Errors name the line and column so a user can fix the file.

use anyhow::{bail, Context, Result};

/// Reads numeric columns `names` (in that order) from CSV text with a header.
/// Columns may come in any order; extra columns are ignored; blank lines and
/// lines starting with `#` are skipped.
pub fn read_columns(text: &str, names: &[&str]) -> Result<Vec<Vec<f64>>> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| {
        let t = l.trim();
        !t.is_empty() && !t.starts_with('#')
    });
    let Some((_, header)) = lines.next() else {
        bail!("empty input: expected a CSV header with columns {}", names.join(","));
    };
    let cols: Vec<&str> = header.split(',').map(|c| c.trim()).collect();
    let mut idx = Vec::with_capacity(names.len());
    for n in names {
        match cols.iter().position(|c| c == n) {
            Some(i) => idx.push(i),
            None => bail!("missing column '{n}' in header '{}' (need {})", header.trim(), names.join(",")),
        }
    }
    let mut rows = Vec::new();
    for (lineno, line) in lines {
        let fields: Vec<&str> = line.split(',').map(|f| f.trim()).collect();
        let mut row = Vec::with_capacity(names.len());
        for (n, &i) in names.iter().zip(&idx) {
            let Some(f) = fields.get(i) else {
                bail!("line {}: missing value for column '{n}'", lineno + 1);
            };
            let v: f64 =
                f.parse().with_context(|| format!("line {}: column '{n}': '{f}' is not a number", lineno + 1))?;
            if !v.is_finite() {
                bail!("line {}: column '{n}': '{f}' is not finite", lineno + 1);
            }
            row.push(v);
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Parses "a,b,c" into three finite numbers.
pub fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(|p| p.trim()).collect();
    if parts.len() != 3 {
        return Err(format!("'{s}': expected three comma-separated numbers"));
    }
    let mut out = [0.0; 3];
    for (o, p) in out.iter_mut().zip(&parts) {
        *o = p.parse::<f64>().map_err(|_| format!("'{p}' is not a number"))?;
        if !o.is_finite() {
            return Err(format!("'{p}' is not finite"));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_by_name() {
        let t = "y, x ,z\n1,2,3\n\n# c\n4,5,6\n";
        let r = read_columns(t, &["x", "y"]).unwrap();
        assert_eq!(r, vec![vec![2.0, 1.0], vec![5.0, 4.0]]);
        assert!(read_columns(t, &["w"]).unwrap_err().to_string().contains("missing column 'w'"));
        let e = read_columns("x,y\n1,a\n", &["x", "y"]).unwrap_err();
        assert!(format!("{e:#}").contains("line 2: column 'y': 'a' is not a number"));
        assert!(read_columns("x,y\n1\n", &["x", "y"]).is_err());
        assert!(read_columns("x,y\n1,nan\n", &["x", "y"]).is_err());
        assert!(read_columns("", &["x"]).is_err());
        assert_eq!(parse_vec3("1, -2,3e-1").unwrap(), [1.0, -2.0, 0.3]);
        assert!(parse_vec3("1,2").is_err());
    }
}
