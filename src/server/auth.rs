//! API keys: `Authorization: Bearer <key>` on HTTP and the WebSocket upgrade, or `token` in the
//! WebSocket `hello` for browsers (which cannot set headers on a WebSocket).

use std::net::SocketAddr;

use axum::extract::{Request, State};
use axum::http::{header, HeaderMap};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::config::ServerConfig;
use super::error::ApiError;
use super::AppState;

#[derive(Debug, Clone)]
pub struct ApiKeys(Vec<String>);

impl ApiKeys {
    /// Constant-time comparison against every key, so timing does not leak a key's prefix.
    pub fn accepts(&self, token: &str) -> bool {
        self.0.iter().fold(false, |ok, k| ok | constant_time_eq(k.as_bytes(), token.as_bytes()))
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The keys to enforce, or None for an open server. Refuses an open server on a non-loopback
/// address unless `insecure_no_auth` says so.
pub fn resolve(cfg: &ServerConfig) -> anyhow::Result<Option<ApiKeys>> {
    let mut keys: Vec<String> = cfg.api_keys.iter().map(|k| k.trim().to_string()).filter(|k| !k.is_empty()).collect();
    if let Some(path) = &cfg.api_keys_file {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading API keys file {}: {e}", path.display()))?;
        let before = keys.len();
        keys.extend(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(String::from));
        if keys.len() == before {
            // An empty keys file is a deployment mistake, not a request to run open.
            anyhow::bail!("API keys file {} holds no key", path.display());
        }
    }
    if keys.is_empty() {
        if !is_loopback(&cfg.addr) && !cfg.insecure_no_auth {
            anyhow::bail!(
                "refusing to serve {} without authentication: give --api-key / --api-keys-file, or --insecure-no-auth to serve it open",
                cfg.addr
            );
        }
        return Ok(None);
    }
    Ok(Some(ApiKeys(keys)))
}

fn is_loopback(addr: &SocketAddr) -> bool {
    addr.ip().is_loopback()
}

/// The bearer token of a request, if it has one.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Middleware for the protected HTTP routes.
pub async fn require_key(State(st): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(keys) = &st.auth {
        if !bearer(req.headers()).is_some_and(|t| keys.accepts(t)) {
            return ApiError::unauthorized().into_response();
        }
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_come_from_flags_and_file_and_compare_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("keys");
        std::fs::write(&file, "# ops team\nalpha\n\n  beta  \n").unwrap();
        let cfg = ServerConfig { api_keys: vec!["gamma".into()], api_keys_file: Some(file.clone()), ..ServerConfig::default() };
        let keys = resolve(&cfg).unwrap().expect("keys");
        for k in ["alpha", "beta", "gamma"] {
            assert!(keys.accepts(k), "{k}");
        }
        for k in ["", "alph", "alphaa", "# ops team", "Alpha"] {
            assert!(!keys.accepts(k), "{k:?}");
        }
        std::fs::write(&file, "# nothing\n").unwrap();
        let err = resolve(&ServerConfig { api_keys_file: Some(file), ..ServerConfig::default() }).unwrap_err();
        assert!(err.to_string().contains("holds no key"), "{err}");
    }

    #[test]
    fn bearer_parsing() {
        let mut h = HeaderMap::new();
        assert_eq!(bearer(&h), None);
        h.insert(header::AUTHORIZATION, "Bearer  k1 ".parse().unwrap());
        assert_eq!(bearer(&h), Some("k1"));
        h.insert(header::AUTHORIZATION, "Basic k1".parse().unwrap());
        assert_eq!(bearer(&h), None);
    }
}
