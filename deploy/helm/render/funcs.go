package main

import (
	"bytes"
	"encoding/base64"
	"fmt"
	"reflect"
	"strings"
	"text/template"
)

// funcMap is the Helm/sprig subset the chart may use, with the semantics of Helm 3 and sprig v3.
// `include` executes templates of root, so it is bound to the template set being rendered.
func funcMap(root *template.Template) template.FuncMap {
	return template.FuncMap{
		"include": func(name string, data interface{}) (string, error) {
			var buf bytes.Buffer
			if err := root.ExecuteTemplate(&buf, name, data); err != nil {
				return "", err
			}
			return buf.String(), nil
		},
		"toYaml":     toYAML,
		"quote":      quote,
		"default":    defaultValue,
		"indent":     indent,
		"nindent":    nindent,
		"required":   required,
		"b64enc":     b64enc,
		"trunc":      trunc,
		"trimSuffix": trimSuffix,
	}
}

// strval is sprig's string conversion.
func strval(v interface{}) string {
	switch t := v.(type) {
	case string:
		return t
	case []byte:
		return string(t)
	case error:
		return t.Error()
	case fmt.Stringer:
		return t.String()
	default:
		return fmt.Sprintf("%v", t)
	}
}

// quote is sprig's quote: each non-nil argument as a Go-quoted string, joined by spaces.
func quote(args ...interface{}) string {
	out := make([]string, 0, len(args))
	for _, a := range args {
		if a != nil {
			out = append(out, fmt.Sprintf("%q", strval(a)))
		}
	}
	return strings.Join(out, " ")
}

// empty is sprig's notion of an unset value: nil, zero numbers, false, and empty strings or collections.
func empty(v interface{}) bool {
	if v == nil {
		return true
	}
	rv := reflect.ValueOf(v)
	switch rv.Kind() {
	case reflect.Array, reflect.Map, reflect.Slice, reflect.String:
		return rv.Len() == 0
	case reflect.Bool:
		return !rv.Bool()
	case reflect.Int, reflect.Int8, reflect.Int16, reflect.Int32, reflect.Int64:
		return rv.Int() == 0
	case reflect.Uint, reflect.Uint8, reflect.Uint16, reflect.Uint32, reflect.Uint64, reflect.Uintptr:
		return rv.Uint() == 0
	case reflect.Float32, reflect.Float64:
		return rv.Float() == 0
	case reflect.Ptr, reflect.Interface:
		return rv.IsNil()
	default:
		return false
	}
}

// defaultValue is sprig's default: `default D V` is V unless V is empty, else D.
func defaultValue(d interface{}, given ...interface{}) interface{} {
	if len(given) == 0 || empty(given[0]) {
		return d
	}
	return given[0]
}

// indent pads every line of v with n spaces.
func indent(n int, v string) string {
	pad := strings.Repeat(" ", n)
	return pad + strings.ReplaceAll(v, "\n", "\n"+pad)
}

// nindent is indent with a leading newline.
func nindent(n int, v string) string {
	return "\n" + indent(n, v)
}

// required fails the render with msg when v is nil or an empty string.
func required(msg string, v interface{}) (interface{}, error) {
	if v == nil {
		return nil, fmt.Errorf("%s", msg)
	}
	if s, ok := v.(string); ok && s == "" {
		return nil, fmt.Errorf("%s", msg)
	}
	return v, nil
}

func b64enc(v string) string {
	return base64.StdEncoding.EncodeToString([]byte(v))
}

// trunc is sprig's trunc: the first c characters, or for c < 0 the last -c.
func trunc(c int, s string) string {
	if c < 0 && len(s)+c > 0 {
		return s[len(s)+c:]
	}
	if c >= 0 && len(s) > c {
		return s[:c]
	}
	return s
}

// trimSuffix is sprig's argument order: `trimSuffix SUFFIX S`.
func trimSuffix(suffix, s string) string {
	return strings.TrimSuffix(s, suffix)
}
