package main

import (
	"encoding/json"
	"fmt"
	"math"
	"regexp"
	"sort"
	"strconv"
	"strings"
)

// plainString matches strings that YAML reads back as the same string without quotes.
var plainString = regexp.MustCompile(`^[A-Za-z_/][A-Za-z0-9_./-]*$`)

// yamlSpecial are plain words that YAML 1.1 or 1.2 would read as something other than a string.
var yamlSpecial = map[string]bool{
	"y": true, "n": true, "yes": true, "no": true, "on": true, "off": true,
	"true": true, "false": true, "null": true, "~": true,
}

// toYAML is Helm's toYaml for values decoded from JSON or YAML: block style, map keys sorted (as
// sigs.k8s.io/yaml does), sequences at their key's indentation, no trailing newline. Strings that
// could read back as another type are double-quoted.
func toYAML(v interface{}) (string, error) {
	var b strings.Builder
	if err := writeNode(&b, v, 0); err != nil {
		return "", err
	}
	return strings.TrimSuffix(b.String(), "\n"), nil
}

func scalarString(s string) string {
	if plainString.MatchString(s) && !yamlSpecial[strings.ToLower(s)] {
		return s
	}
	var b strings.Builder
	enc := json.NewEncoder(&b)
	enc.SetEscapeHTML(false)
	if err := enc.Encode(s); err != nil {
		return strconv.Quote(s)
	}
	return strings.TrimSuffix(b.String(), "\n")
}

func formatFloat(f float64) (string, error) {
	if math.IsNaN(f) || math.IsInf(f, 0) {
		return "", fmt.Errorf("toYaml: %v has no JSON value", f)
	}
	if f == math.Trunc(f) && math.Abs(f) < 1e15 {
		return strconv.FormatInt(int64(f), 10), nil
	}
	s := strconv.FormatFloat(f, 'g', -1, 64)
	if i := strings.IndexByte(s, 'e'); i >= 0 && !strings.Contains(s[:i], ".") {
		s = s[:i] + ".0" + s[i:] // YAML 1.1 readers need a dot in a float with an exponent
	}
	return s, nil
}

// scalar formats v if it is a scalar or an empty collection (written inline); ok is false otherwise.
func scalar(v interface{}) (string, bool, error) {
	switch t := v.(type) {
	case nil:
		return "null", true, nil
	case bool:
		return strconv.FormatBool(t), true, nil
	case string:
		return scalarString(t), true, nil
	case float64:
		s, err := formatFloat(t)
		return s, true, err
	case float32:
		s, err := formatFloat(float64(t))
		return s, true, err
	case int:
		return strconv.Itoa(t), true, nil
	case int64:
		return strconv.FormatInt(t, 10), true, nil
	case json.Number:
		return t.String(), true, nil
	case map[string]interface{}:
		if len(t) == 0 {
			return "{}", true, nil
		}
		return "", false, nil
	case []interface{}:
		if len(t) == 0 {
			return "[]", true, nil
		}
		return "", false, nil
	default:
		return "", false, fmt.Errorf("toYaml: unsupported type %T", v)
	}
}

// writeNode writes v as a block starting at column `ind` of a fresh line.
func writeNode(b *strings.Builder, v interface{}, ind int) error {
	pad := strings.Repeat(" ", ind)
	if s, ok, err := scalar(v); err != nil {
		return err
	} else if ok {
		b.WriteString(pad + s + "\n")
		return nil
	}
	switch t := v.(type) {
	case map[string]interface{}:
		keys := make([]string, 0, len(t))
		for k := range t {
			keys = append(keys, k)
		}
		sort.Strings(keys)
		for _, k := range keys {
			child := t[k]
			s, ok, err := scalar(child)
			if err != nil {
				return err
			}
			b.WriteString(pad + scalarString(k) + ":")
			if ok {
				b.WriteString(" " + s + "\n")
				continue
			}
			b.WriteString("\n")
			childInd := ind + 2
			if _, isList := child.([]interface{}); isList {
				childInd = ind
			}
			if err := writeNode(b, child, childInd); err != nil {
				return err
			}
		}
	case []interface{}:
		for _, item := range t {
			var sub strings.Builder
			if err := writeNode(&sub, item, ind+2); err != nil {
				return err
			}
			// The item's block starts at ind+2; its first line takes the dash instead.
			b.WriteString(pad + "- " + sub.String()[ind+2:])
		}
	}
	return nil
}
