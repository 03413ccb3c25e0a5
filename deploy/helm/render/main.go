// Command render renders a Helm chart's templates with Go's text/template, the engine Helm itself uses,
// so that the chart under deploy/helm can be checked where the helm binary cannot be installed.
//
// It implements the subset of Helm that the chart uses and nothing more: the .Values, .Release and
// .Chart objects, templates/_*.tpl partials, NOTES.txt, and the functions listed in funcs.go (include,
// toYaml, quote, default, indent, nindent, required, b64enc, trunc, trimSuffix, plus the text/template
// builtins such as printf). A template that calls anything else fails to parse, which keeps the chart
// to functions that behave here exactly as in Helm.
//
// It is stricter than `helm template`: a missing map key is an error (missingkey=error), so a typo in
// a .Values path fails the render instead of rendering an empty string.
//
// Values and chart metadata are read as JSON (the Go standard library has no YAML parser; the test
// driver converts values.yaml and Chart.yaml with PyYAML). Several -values files are merged in order
// with Helm's rules: maps merge key by key, anything else replaces, and null deletes a key.
//
// Usage:
//
//	render -chart DIR -chart-meta chart.json -values a.json [-values b.json ...]
//	       [-release NAME] [-namespace NS] [-notes FILE] > manifests.yaml
package main

import (
	"encoding/json"
	"flag"
	"fmt"
	"io"
	"os"
	"strings"
)

// listFlag collects a repeated string flag.
type listFlag []string

func (l *listFlag) String() string { return strings.Join(*l, ",") }

func (l *listFlag) Set(v string) error {
	*l = append(*l, v)
	return nil
}

func readJSON(path string) (map[string]interface{}, error) {
	data, err := os.ReadFile(path)
	if err != nil {
		return nil, err
	}
	var out map[string]interface{}
	if err := json.Unmarshal(data, &out); err != nil {
		return nil, fmt.Errorf("%s: %w", path, err)
	}
	if out == nil {
		out = map[string]interface{}{}
	}
	return out, nil
}

func run(args []string, stdout io.Writer) error {
	fs := flag.NewFlagSet("render", flag.ContinueOnError)
	chartDir := fs.String("chart", "", "chart directory (Chart.yaml, templates/)")
	chartMeta := fs.String("chart-meta", "", "Chart.yaml converted to JSON")
	release := fs.String("release", "abp", "release name")
	namespace := fs.String("namespace", "default", "release namespace")
	notesOut := fs.String("notes", "", "write the rendered NOTES.txt here")
	var valueFiles listFlag
	fs.Var(&valueFiles, "values", "values file as JSON (repeatable, later files win)")
	if err := fs.Parse(args); err != nil {
		return err
	}
	if *chartDir == "" || *chartMeta == "" || len(valueFiles) == 0 {
		return fmt.Errorf("-chart, -chart-meta and at least one -values are required")
	}
	meta, err := readJSON(*chartMeta)
	if err != nil {
		return err
	}
	values := map[string]interface{}{}
	for _, f := range valueFiles {
		v, err := readJSON(f)
		if err != nil {
			return err
		}
		values = mergeValues(values, v)
	}
	chart, err := LoadChart(*chartDir)
	if err != nil {
		return err
	}
	out, err := chart.Render(values, meta, Release{Name: *release, Namespace: *namespace})
	if err != nil {
		return err
	}
	if _, err := io.WriteString(stdout, out.Manifests); err != nil {
		return err
	}
	if *notesOut != "" {
		return os.WriteFile(*notesOut, []byte(out.Notes), 0o644)
	}
	return nil
}

func main() {
	if err := run(os.Args[1:], os.Stdout); err != nil {
		fmt.Fprintf(os.Stderr, "render: error: %v\n", err)
		os.Exit(1)
	}
}
