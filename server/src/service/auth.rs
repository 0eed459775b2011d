//! Bearer-token authentication (`serve --auth-token-file FILE`).
//!
//! The file holds one token per line, optionally followed by a name for
//! the logs and the stats (`<token> [name]`); blank lines and lines
//! starting with `#` are skipped. Every call but `grpc.health.v1.Health`
//! must carry `authorization: Bearer <token>` with one of them; a missing,
//! malformed or unknown token is refused with UNAUTHENTICATED and logged
//! with the peer's address, never with the token. Tokens are compared in
//! constant time. SIGHUP re-reads the file ([`TokenFile::reload`]): calls
//! from then on are checked against the new tokens; open Control streams,
//! which were checked when they opened, go on.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

/// Shortest token accepted, in characters: a token is a shared secret,
/// and a short one can be guessed (`openssl rand -hex 32` makes 64).
pub const MIN_TOKEN_CHARS: usize = 16;

/// The authenticated caller of a request: the name of the token it
/// carried. The interceptor puts it in the request's extensions.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller(pub Arc<str>);

/// One reading of the token file.
#[derive(Default)]
pub struct Tokens {
    entries: Vec<Entry>,
}

struct Entry {
    token: Box<[u8]>,
    name: Arc<str>,
}

impl Tokens {
    /// Parses the file's text; errors name the line, never the token.
    pub fn parse(text: &str) -> Result<Tokens, String> {
        let mut entries: Vec<Entry> = Vec::new();
        let mut lines_of: Vec<usize> = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let number = i + 1;
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let (token, name) = match line.split_once(char::is_whitespace) {
                Some((t, n)) => (t, n.trim()),
                None => (line, ""),
            };
            if token.chars().count() < MIN_TOKEN_CHARS {
                return Err(format!(
                    "line {number}: the token is shorter than {MIN_TOKEN_CHARS} characters"
                ));
            }
            if !token.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(format!(
                    "line {number}: a token is printable ASCII without spaces \
                     (it travels in an HTTP header)"
                ));
            }
            if let Some(k) = entries.iter().position(|e| *e.token == *token.as_bytes()) {
                return Err(format!(
                    "line {number}: the same token as line {}",
                    lines_of[k]
                ));
            }
            let name = if name.is_empty() {
                format!("line {number}")
            } else {
                name.to_string()
            };
            entries.push(Entry {
                token: token.as_bytes().into(),
                name: name.into(),
            });
            lines_of.push(number);
        }
        if entries.is_empty() {
            return Err("no tokens in it (one `<token> [name]` per line)".into());
        }
        Ok(Tokens { entries })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The name of `presented`'s token, if it is one of them. Every token
    /// is compared, each in constant time (only a length mismatch ends a
    /// comparison early), so the time taken says nothing of which token
    /// matched or how much of one did.
    pub fn find(&self, presented: &[u8]) -> Option<Arc<str>> {
        let mut found = None;
        for e in &self.entries {
            let equal: bool = e.token.ct_eq(presented).into();
            if equal && found.is_none() {
                found = Some(e.name.clone());
            }
        }
        found
    }
}

/// Why a request was refused (the log's `reason`; the client gets the
/// same words, which say nothing about the tokens).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    Missing,
    Malformed,
    Unknown,
}

impl Refusal {
    fn reason(self) -> &'static str {
        match self {
            Refusal::Missing => "no authorization header",
            Refusal::Malformed => "the authorization header is not `Bearer <token>`",
            Refusal::Unknown => "unknown token",
        }
    }

    fn status(self) -> Status {
        Status::unauthenticated(match self {
            Refusal::Missing => "this server needs a token: send `authorization: Bearer <token>`",
            Refusal::Malformed => "the authorization header must be `Bearer <token>`",
            Refusal::Unknown => "the token is not valid on this server",
        })
    }
}

/// The token out of an `authorization` header value: scheme `Bearer`
/// (any case), one or more spaces, the token.
fn bearer(value: &[u8]) -> Result<&[u8], Refusal> {
    const SCHEME: &[u8] = b"bearer";
    if value.len() <= SCHEME.len() || !value[..SCHEME.len()].eq_ignore_ascii_case(SCHEME) {
        return Err(Refusal::Malformed);
    }
    let rest = &value[SCHEME.len()..];
    if rest[0] != b' ' {
        return Err(Refusal::Malformed);
    }
    let token = rest.trim_ascii();
    if token.is_empty() {
        return Err(Refusal::Malformed);
    }
    Ok(token)
}

/// The token file and its current tokens, shared by every connection.
pub struct TokenFile {
    path: PathBuf,
    current: RwLock<Arc<Tokens>>,
}

impl TokenFile {
    /// Reads `path`; an unreadable or invalid file is an error naming it.
    pub fn open(path: &Path) -> Result<TokenFile, String> {
        let tokens = read(path)?;
        Ok(TokenFile {
            path: path.to_path_buf(),
            current: RwLock::new(Arc::new(tokens)),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Re-reads the file. On success its tokens replace the old ones (and
    /// their number is returned); on failure the old ones stay in force.
    pub fn reload(&self) -> Result<usize, String> {
        let tokens = read(&self.path)?;
        let n = tokens.len();
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(tokens);
        Ok(n)
    }

    pub fn tokens(&self) -> Arc<Tokens> {
        self.current
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The caller of a request with this `authorization` header value.
    pub fn check(&self, header: Option<&[u8]>) -> Result<Caller, Refusal> {
        let token = bearer(header.ok_or(Refusal::Missing)?)?;
        self.tokens()
            .find(token)
            .map(Caller)
            .ok_or(Refusal::Unknown)
    }
}

fn read(path: &Path) -> Result<Tokens, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("reading the token file {}: {e}", path.display()))?;
    Tokens::parse(&text).map_err(|e| format!("the token file {}: {e}", path.display()))
}

/// The interceptor in front of every service but health: lets a request
/// through with its [`Caller`] in the extensions, or refuses it.
#[derive(Clone)]
pub struct Authenticate(pub Arc<TokenFile>);

impl tonic::service::Interceptor for Authenticate {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        let header = request
            .metadata()
            .get("authorization")
            .map(|v| v.as_bytes());
        match self.0.check(header) {
            Ok(caller) => {
                request.extensions_mut().insert(caller);
                Ok(request)
            }
            Err(refusal) => {
                let peer: Option<SocketAddr> = request.remote_addr();
                tracing::warn!(
                    peer = %peer.map_or_else(|| "unknown".to_string(), |p| p.to_string()),
                    reason = refusal.reason(),
                    "refused a call: UNAUTHENTICATED"
                );
                Err(refusal.status())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: &str = "0123456789abcdef0123";
    const B: &str = "fedcba9876543210fedc";

    #[test]
    fn parses_tokens_names_comments_and_blank_lines() {
        let t = Tokens::parse(&format!("# robots\n\n{A} robot-7\n  {B}\t ops tool \n")).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t.find(A.as_bytes()).as_deref(), Some("robot-7"));
        assert_eq!(t.find(B.as_bytes()).as_deref(), Some("ops tool"));
        assert_eq!(t.find(b"0123456789abcdef012"), None);
        assert_eq!(t.find(b"0123456789abcdef01234"), None);
        assert_eq!(t.find(b""), None);
        // Unnamed: the line.
        let t = Tokens::parse(&format!("\n{A}\n")).unwrap();
        assert_eq!(t.find(A.as_bytes()).as_deref(), Some("line 2"));
    }

    #[test]
    fn refuses_bad_files_naming_the_line_not_the_token() {
        let short = Tokens::parse("ok-token-but-long\nshort name\n")
            .err()
            .unwrap();
        assert!(short.starts_with("line 2:"), "{short}");
        assert!(!short.contains("short name"), "{short}");
        let dup = Tokens::parse(&format!("{A} a\n{A} b\n")).err().unwrap();
        assert_eq!(dup, "line 2: the same token as line 1");
        let odd = Tokens::parse("0123456789abcdéf0123\n").err().unwrap();
        assert!(odd.starts_with("line 1:"), "{odd}");
        assert!(Tokens::parse("# nothing\n\n").is_err());
    }

    #[test]
    fn the_header_must_be_bearer_and_a_known_token() {
        let dir = std::env::temp_dir().join(format!("freepush-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokens");
        std::fs::write(&path, format!("{A} robot\n")).unwrap();
        let file = TokenFile::open(&path).unwrap();
        let ok = |h: String| file.check(Some(h.as_bytes()));
        assert_eq!(ok(format!("Bearer {A}")), Ok(Caller("robot".into())));
        assert_eq!(ok(format!("bearer  {A} ")), Ok(Caller("robot".into())));
        assert_eq!(file.check(None), Err(Refusal::Missing));
        assert_eq!(ok(A.to_string()), Err(Refusal::Malformed));
        assert_eq!(ok(format!("Basic {A}")), Err(Refusal::Malformed));
        assert_eq!(ok(format!("Bearer{A}")), Err(Refusal::Malformed));
        assert_eq!(ok("Bearer ".into()), Err(Refusal::Malformed));
        assert_eq!(ok(format!("Bearer {B}")), Err(Refusal::Unknown));

        // Reload: the new tokens replace the old; a bad file keeps them.
        std::fs::write(&path, format!("{B} tool\n")).unwrap();
        assert_eq!(file.reload(), Ok(1));
        assert_eq!(ok(format!("Bearer {A}")), Err(Refusal::Unknown));
        assert_eq!(ok(format!("Bearer {B}")), Ok(Caller("tool".into())));
        std::fs::write(&path, "short\n").unwrap();
        assert!(file.reload().is_err());
        assert_eq!(ok(format!("Bearer {B}")), Ok(Caller("tool".into())));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn refusals_say_nothing_of_the_tokens() {
        for r in [Refusal::Missing, Refusal::Malformed, Refusal::Unknown] {
            let s = r.status();
            assert_eq!(s.code(), tonic::Code::Unauthenticated);
            assert!(!s.message().contains(A));
        }
    }
}
